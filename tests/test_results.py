"""The pieces of the ablation runner: the results store, the experiment grids and scales, training
snapshots, job settings and hashes, and a job whose training diverges."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from tests.test_train import synthetic_dataset, tiny
from warpmb import train as T
from warpmb.experiments import (EXPERIMENTS, SCALES, Setting, get_experiment, get_scale, horizon_for_span,
                                width_for_budget)
from warpmb.jobs import Job, estimate, plan_jobs, resume_interval, run_job, train_job
from warpmb.results import RECORD_FORMAT, Store, checkpoint_name
from warpmb.tasks import get_task


def test_store_writes_atomically_and_finds_records(tmp_path):
    st = Store(tmp_path)
    rec = dict(experiment="e", job_id="j", checkpoint=checkpoint_name(30), job_hash="abc", x=1)
    path = st.write(rec)
    assert path == tmp_path / "records" / "e" / "j" / "u00000030.json"
    assert st.read("e", "j", "u00000030")["format"] == RECORD_FORMAT
    assert st.has("e", "j", "u00000030", "abc") and not st.has("e", "j", "u00000030", "other")
    assert not list(path.parent.glob(".*.tmp"))  # the temporary file was renamed into place
    path.with_name("u00000015.json").write_text("{ truncated")  # an unreadable record counts as none
    assert st.read("e", "j", "u00000015") is None
    assert [r["checkpoint"] for r in st.records()] == ["u00000030"] and st.experiments() == ["e"]
    with pytest.raises(ValueError, match="needs 'job_hash'"):
        st.write(dict(experiment="e", job_id="j", checkpoint="true"))
    assert checkpoint_name(None) == "true"


def test_every_experiment_has_a_doc_unique_labels_and_runs_on_its_default_tasks():
    for name, exp in EXPERIMENTS.items():
        assert exp.doc and "\n" not in exp.doc
        pairs = exp.grid(exp.default_tasks)
        assert pairs, name
        labels = [(s.label, t) for s, t in pairs]
        assert len(labels) == len(set(labels)), name
        assert len({s.slug for s, _ in pairs}) == len({s.label for s, _ in pairs}), name
    with pytest.raises(ValueError, match="unknown experiment 'x'; known: det-vs-stoch"):
        get_experiment("x")
    with pytest.raises(ValueError, match="unknown scale 'x'; known: smoke, small, medium, paper"):
        get_scale("x")


def test_grids_follow_the_paper():
    ts = get_experiment("timestep")
    walker = {s.train["dt"] for s, t in ts.grid(("walker-walk",))}
    cart = {s.train["dt"] for s, t in ts.grid(("cartpole-swingup",))}
    assert walker == {0.005, 0.01, 0.02, 0.025, 0.04, 0.05, 0.1}  # 1/200 ... 1/10 s
    assert cart == {0.01, 0.02, 0.04, 0.05, 0.1}  # multiples of the 0.01 s dataset step only
    wt = get_experiment("walker-transfer").grid(("walker-stand", "walker-walk", "walker-run"))
    assert len(wt) == 3 + 3 * 2 * 3  # the true model on each, det and stoch from each to each
    hs = [s.label for s in get_experiment("multistep-horizon").settings]
    assert hs == ["H=1", "H=3", "H=5", "H=10", "H=20"]
    assert {s.model for s in get_experiment("det-vs-stoch").settings} == {"true", "det", "stoch"}
    with pytest.raises(ValueError, match="model 'bayes' is not known"):
        Setting("x", "bayes")


def test_fixed_compute_keeps_the_planning_flops():
    from warpmb.config import paper_model
    m = paper_model("cartpole", "det")
    t = get_task("cartpole-swingup")
    flops = lambda w: m.replace(hidden_units=w).flops_per_row_step(t.obs_dim, t.act_dim)  # noqa: E731
    for e in (1, 2, 3, 10):
        w = width_for_budget("cartpole-swingup", "det", 2, 128, e, 5)
        assert w % 8 == 0
        assert abs(e * flops(w) - 5 * flops(128)) / (5 * flops(128)) < 0.05, (e, w)
    assert width_for_budget("cartpole-swingup", "det", 2, 128, 5, 5) == 128
    assert horizon_for_span("cartpole-swingup", "det", 20, 0.05) == 4  # 20 x 0.01 s = 4 x 0.05 s
    assert horizon_for_span("walker-walk", "stoch", 1, 0.005) == 1


def test_snapshots_every_k_updates_survive_a_resume(tmp_path):
    ds = synthetic_dataset(tmp_path / "data")
    cfg = tiny(updates=60, checkpoint_every=20, log_every=10)
    ck = tmp_path / "m.pt"
    T.train(cfg, ds, ck, progress=False, stop_after=40, snapshot_every=20)
    assert sorted(T.list_snapshots(ck)) == [20, 40]
    first = T.list_snapshots(ck)[20].stat().st_mtime_ns
    T.train(cfg, ds, ck, progress=False, snapshot_every=20)
    snaps = T.list_snapshots(ck)
    assert sorted(snaps) == [20, 40, 60] and snaps[20].stat().st_mtime_ns == first
    model, info = T.load_checkpoint(snaps[40])
    assert info["updates_done"] == 40 and info["snapshot"] and "optimizer" not in torch.load(snaps[40])
    final, finfo = T.load_checkpoint(ck)
    m60, _ = T.load_checkpoint(snaps[60])
    for a, b in zip(final.state_dict().values(), m60.state_dict().values()):
        assert torch.equal(a, b)  # the last snapshot is the finished model
    assert finfo["updates_done"] == 60 and "snapshot" not in finfo  # the main checkpoint is unchanged
    with pytest.raises(ValueError, match="--snapshot-every 15 must be a positive multiple of --log-every 10"):
        T.train(cfg, ds, tmp_path / "n.pt", progress=False, snapshot_every=15)


def _job(tmp_path, setting, data, **kw) -> Job:
    sc = SCALES["smoke"]
    return Job("exp", setting, "cartpole-swingup", 0, sc, True, str(tmp_path / "store"), "cpu", str(data),
               {"source": str(data)}, False, **kw)


def test_job_settings_hash_and_shared_models(tmp_path):
    base = _job(tmp_path, Setting("det", "det"), tmp_path)
    other = _job(tmp_path, Setting("det replan", "det", planner={"replan_interval": 0.02}), tmp_path)
    assert base.job_hash != other.job_hash  # the planner is part of the job
    assert base.model_path() == other.model_path()  # the training is not: the model is shared
    assert base.job_id == "smoke-cartpole-swingup-det-seed0"
    tc = base.train_config()
    assert (tc.hidden_units, tc.updates, tc.checkpoint_every, tc.horizon) == (32, 30, 15, 20)
    assert base.planner_config().n_particles == 16 and base.planner_config().n_elites == 2
    assert base.checkpoints() == [15, 30] and base.final_checkpoint == "u00000030"
    assert _job(tmp_path, Setting("true", "true"), tmp_path).checkpoints() == [None]
    noisy = _job(tmp_path, Setting("det n", "det", {"input_noise": 0.1}), tmp_path)
    assert noisy.model_path() != base.model_path()


def test_plan_and_estimate(tmp_path):
    exp = get_experiment("replan-interval")
    jobs = plan_jobs(exp, ("cartpole-swingup", "finger-spin"), 2, SCALES["small"], tmp_path, "cpu")
    est = estimate(jobs)
    assert est["jobs"] == 2 * 2 * 12 and est["done"] == 0
    assert est["datasets"] == 2 and est["models"] == 2 * 2 * 2  # tasks x model types x seeds
    assert est["updates"] == est["models"] * 12_000 and est["models_trained"] == 0
    mp = jobs[1].model_path()  # a model whose last snapshot is in the store counts as trained
    mp.parent.mkdir(parents=True)
    (mp.parent / f"{mp.name}.u00006000.pt").touch()
    assert estimate(jobs)["models_trained"] == 0
    (mp.parent / f"{mp.name}.u00012000.pt").touch()
    assert estimate(jobs)["models_trained"] == 1
    # final model only: one evaluation per job, 2 full episodes each (cartpole 1000 steps, finger 2000)
    assert est["eval_episodes"] == 48 * 2
    steps = 2 * 12 * 2 * (1000 + 2000)
    assert est["eval_env_steps"] == steps
    dl = plan_jobs(get_experiment("dataset-level"), ("cartpole-swingup",), 1, SCALES["smoke"], tmp_path, "cpu")
    assert sorted(j.setting.label for j in dl) == ["det level 0", "det level 1", "stoch level 0", "stoch level 1"]


def _fake_data_root(root, with_hashes=True, returns=(), extra_levels=()):
    """A --data-root holding a meta.json of cartpole-swingup's smoke levels and ``extra_levels`` (no
    episodes needed to plan)."""
    sc, task, returns = SCALES["smoke"], get_task("cartpole-swingup"), list(returns)
    ids = list(sc.levels) + list(extra_levels)
    levels = {str(lv): dict(n_episodes=sc.episodes_per_level, returns=[float(lv)] * sc.episodes_per_level + returns,
                            **({"settings_hash": f"h{lv}"} if with_hashes else {})) for lv in ids}
    (root / task.name).mkdir(parents=True)
    (root / task.name / "meta.json").write_text(json.dumps(dict(task=task.name, base_dt=task.base_dt,
                                                                 level_ids=ids, levels=levels)))
    return root


def test_a_moved_dataset_keeps_its_jobs_and_models(tmp_path):
    """The job hash and the model's folder follow the dataset's level hashes, not where it lies; a
    dataset without level hashes is known by its path."""
    exp, sc = get_experiment("det-vs-stoch"), SCALES["smoke"]

    def plan(root):
        return {j.setting.label: j for j in plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu",
                                                      data_root=root)}
    a, b = plan(_fake_data_root(tmp_path / "a")), plan(_fake_data_root(tmp_path / "b"))
    assert a["det"].data_path != b["det"].data_path
    assert a["det"].job_hash == b["det"].job_hash and a["det"].model_path() == b["det"].model_path()
    assert "source" not in a["det"].data_id
    e = plan(_fake_data_root(tmp_path / "e", returns=[1.5]))  # same collection settings, other episodes
    assert e["det"].job_hash != a["det"].job_hash and e["det"].model_path() != a["det"].model_path()
    # a setting without levels trains on every level of the folder, beyond the smoke scale's 0 and 1;
    # one that names its levels does not, and keeps its job when the folder gains others
    f = plan(_fake_data_root(tmp_path / "f", extra_levels=[2, 3, 4]))
    assert f["det"].job_hash != a["det"].job_hash and f["det"].model_path() != a["det"].model_path()
    by_level = [{j.setting.label: j for j in plan_jobs(get_experiment("dataset-level"), ("cartpole-swingup",), 1,
                                                       sc, tmp_path / "s", "cpu", data_root=tmp_path / r)}
                for r in ("a", "f")]
    assert by_level[0]["det level 1"].job_hash == by_level[1]["det level 1"].job_hash
    assert by_level[0]["det level 1"].model_path() == by_level[1]["det level 1"].model_path()
    c, d = plan(_fake_data_root(tmp_path / "c", False)), plan(_fake_data_root(tmp_path / "d", False))
    assert c["det"].job_hash != d["det"].job_hash and c["det"].data_id["source"] == str((tmp_path / "c" /
                                                                                       "cartpole-swingup").resolve())
    assert a["true"].job_hash == c["true"].job_hash  # the true model reads no dataset


def test_a_diverging_job_records_what_it_has_and_is_done(tmp_path, monkeypatch):
    synthetic_dataset(tmp_path / "data")
    real, calls = T.multistep_loss, [0]

    def poisoned(*a, **kw):
        calls[0] += 1
        out = real(*a, **kw)
        return out * float("nan") if calls[0] > 20 else out

    monkeypatch.setattr(T, "multistep_loss", poisoned)
    job = _job(tmp_path, Setting("det", "det", {"dt": 0.02, "horizon": 2}), tmp_path / "data")
    out = run_job(job)
    assert out["status"] == "diverged" and out["records"] == 2
    st = Store(job.store)
    recs = {r["checkpoint"]: r for r in st.records("exp")}
    assert recs["u00000015"]["status"] == "ok" and not recs["u00000015"]["final"]
    assert recs["u00000030"]["status"] == "diverged" and recs["u00000030"]["final"]
    assert "non-finite loss at update" in recs["u00000030"]["error"]
    assert job.done() and run_job(job)["status"] == "skipped"
    log = st.log_path("exp", job.job_id).read_text()
    assert "training stopped: non-finite loss" in log


def test_a_job_killed_mid_training_resumes_from_its_last_checkpoint(tmp_path, monkeypatch):
    """Checkpoints every RESUME_EVERY updates, not only at the snapshots: a training killed at update
    26 of 30 (one snapshot, at 30) continues from update 20."""
    small = SCALES["small"]
    assert resume_interval(small) == 1000 and resume_interval(small.with_snapshots(600)) == 600
    assert resume_interval(dataclasses.replace(small, log_every=300)) == 900  # a multiple of log_every
    synthetic_dataset(tmp_path / "data")
    monkeypatch.setattr("warpmb.jobs.RESUME_EVERY", 10)
    real, calls = T.multistep_loss, [0]

    def killed(*a, **kw):
        calls[0] += 1
        if calls[0] > 26:
            raise RuntimeError("killed")
        return real(*a, **kw)

    monkeypatch.setattr(T, "multistep_loss", killed)
    job = _job(tmp_path, Setting("det", "det", {"dt": 0.02, "horizon": 2}), tmp_path / "data")
    job = dataclasses.replace(job, scale=job.scale.with_snapshots(30))
    assert resume_interval(job.scale) == 10 and job.train_config().checkpoint_every == 30
    with pytest.raises(RuntimeError, match="killed"):
        train_job(job)
    assert T.load_checkpoint(job.model_path())[1]["updates_done"] == 20
    monkeypatch.setattr(T, "multistep_loss", real)
    assert train_job(job)["status"] == "trained"
    _, info = T.load_checkpoint(job.model_path())
    assert info["updates_done"] == 30 and info["finished"]
    assert "resuming" in Store(job.store).log_path("exp", job.job_id).read_text()
    assert sorted(T.list_snapshots(job.model_path())) == [30]


def test_the_learner_precision_reaches_the_rounds_and_leaves_the_job_hashes(tmp_path, monkeypatch):
    """ablate --learner-precision: an execution option of the learner source's collection (the jobs
    and their hashes are the fp32 plan's), handed to the rounds' LearnerConfig when the job collects."""
    import warpmb.collect as collect_mod
    from warpmb import jobs as jobs_mod
    exp, sc = get_experiment("data-source"), SCALES["smoke"]
    fp32 = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path, "cpu")
    bf16 = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path, "cpu", learner_precision="bf16")
    assert [j.job_hash for j in bf16] == [j.job_hash for j in fp32]
    job = next(j for j in bf16 if j.setting.data_source == "learner")
    got = {}

    class Stop(Exception):
        pass

    def fake_collect(task, path, *, learner=None, **kwargs):
        got.update(precision=learner.precision, path=path)
        raise Stop
    monkeypatch.setattr(collect_mod, "collect_dataset", fake_collect)
    with pytest.raises(Stop):
        jobs_mod._train(job, Store(tmp_path), {}, False)
    assert got["precision"] == "bf16" and str(got["path"]) == job.data_path


def test_settings_pick_the_jobs_before_their_datasets_are_looked_up(tmp_path, capsys):
    """plan_jobs(settings=...): a --data-root holding the mpc source's dataset alone serves the mpc settings of
    data-source (the other sources' datasets are not asked for), whose jobs then pool no other source;
    with the store's datasets every job pools all of the experiment's sources, whichever settings a command
    picks (one yardstick for a study run in several commands); an unknown label names the allowed ones."""
    exp, sc = get_experiment("data-source"), SCALES["smoke"]
    root = _fake_data_root(tmp_path / "r")
    with pytest.raises(ValueError, match="cartpole-swingup-learner"):
        plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", data_root=root)
    jobs = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", data_root=root,
                     settings=["det mpc", "stoch mpc"])
    assert [j.setting.label for j in jobs] == ["det mpc", "stoch mpc"] and all(j.test_data == () for j in jobs)
    both = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", settings=["det mpc", "det learner"])
    one = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", settings=["stoch mpc-starts"])
    assert [s for s, _ in both[0].test_data] == [s for s, _ in one[0].test_data] == ["mpc", "learner", "mpc-starts"]
    assert both[0].test_data == one[0].test_data
    est = estimate(one)  # its pooled MSE collects the two datasets no picked setting trains on
    assert est["datasets"] == 3 and est["learner_models"] == len(sc.levels) - 1
    import shutil  # a --data-root with two of the three sources: the mpc jobs pool those two
    shutil.copytree(root / "cartpole-swingup", root / "cartpole-swingup-learner")
    two = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", data_root=root, settings=["det mpc"])
    assert two[0].test_data == (("mpc", str(root / "cartpole-swingup")),
                                ("learner", str(root / "cartpole-swingup-learner")))
    bad = root / "cartpole-swingup-mpc-starts"  # there, but of another time step: left out, and said so
    shutil.copytree(root / "cartpole-swingup", bad)
    (bad / "meta.json").write_text((bad / "meta.json").read_text().replace('"base_dt": 0.01', '"base_dt": 0.02'))
    capsys.readouterr()
    again = plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", data_root=root, settings=["det mpc"])
    assert again[0].test_data == two[0].test_data
    assert "the pooled test MSE leaves out mpc-starts" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--settings 'det mpo' is not a setting of data-source.*allowed: true, det mpc"):
        plan_jobs(exp, ("cartpole-swingup",), 1, sc, tmp_path / "s", "cpu", settings=["det mpo"])
