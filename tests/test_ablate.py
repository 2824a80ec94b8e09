"""The ablation runner end to end at smoke scale on the CPU: every experiment, kill and resume, a
process pool, a local Ray instance, the report of the store, and refused command lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from warpmb import ablate, report
from warpmb.experiments import BEYOND_TASKS, EXPERIMENTS, SCALES, Setting
from warpmb.jobs import ensure_dataset, plan_jobs
from warpmb.results import Store
from warpmb.tasks import get_task

SMOKE = SCALES["smoke"]
CARTPOLE = ["--tasks", "cartpole-swingup"]
COMMON = ["--seeds", "1", "--scale", "smoke", "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One store for every experiment (datasets and models are shared between them, as in real use)."""
    return tmp_path_factory.mktemp("ablate")


@pytest.fixture(scope="module")
def data_root(store):
    """The smoke dataset of cartpole-swingup, collected once, for runs that pass --data-root."""
    ensure_dataset(Store(store), "cartpole-swingup", SMOKE, "cpu")
    return store / "data"


def _records(root, experiment):
    return list(Store(root).records(experiment))


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_experiment_runs_end_to_end_at_smoke_scale(store, data_root, name, capsys):
    exp = EXPERIMENTS[name]
    tasks = ["walker-stand", "walker-walk"] if name == "walker-transfer" else CARTPOLE[1:]
    assert ablate.main([name, "--tasks", *tasks, *COMMON, "--out", str(store)]) == 0
    err = capsys.readouterr().err
    pairs = exp.grid(tuple(tasks))
    pairs = [(s, t) for s, t in pairs if set(s.train.get("levels", ())) <= set(SMOKE.levels)]
    assert f"{len(pairs)} jobs (0 done, {len(pairs)} to run)" in err
    recs = _records(store, name)
    final = [r for r in recs if r["final"]]
    assert len(final) == len(pairs) and all(r["status"] == "ok" for r in recs)
    n_learned = sum(s.model != "true" for s, _ in pairs)
    per_job = SMOKE.n_snapshots if exp.curves else 1
    assert len(recs) == n_learned * per_job + (len(pairs) - n_learned)
    for r in recs:
        assert len(r["episode_rewards"]) == SMOKE.eval_episodes
        assert np.isfinite(r["normalized_reward_mean"]) and 0 <= r["normalized_reward_mean"] <= 1000
        assert r["device"] == "cpu" and "torch" in r["versions"] and r["timings"]["job_wall_s"] > 0
        assert len(r["date"]) == 10 and r["date"][:2] == "20"  # YYYY-MM-DD (UTC)
        assert r["settings"]["planner"]["n_particles"] == 16 and r["job_hash"]
        if r["model"] != "true":
            assert r["settings"]["train"]["updates"] == 30
            if r["data_source"] == "mpc-starts":  # its smoke episodes (25 steps) are shorter than the MSE's 0.5 s
                assert r["mse"] is None
            else:
                assert r["mse"] is not None and np.isfinite(r["mse"])
                assert np.mean(r["mse_per_dim"]) == pytest.approx(r["mse"])
            assert r["backend"] == "torch" and r["updates"] in (15, 30)
    # the settings reach the jobs
    if name == "timestep":
        dts = {r["settings"]["train"]["dt"] for r in recs}
        assert dts == {0.01, 0.02, 0.04, 0.05, 0.1}  # 1/200 and 1/40 s are no multiples of cartpole's 0.01 s
        h = {r["settings"]["train"]["dt"]: r["settings"]["train"]["horizon"] for r in recs if r["model"] == "det"}
        assert h[0.01] == 20 and h[0.1] == 2  # the multi-step loss spans the paper's 0.2 s
    if name == "fixed-compute":
        w = {r["settings"]["train"]["ensemble_size"]: r["settings"]["train"]["hidden_units"]
             for r in recs if r["model"] == "det"}
        assert w[5] == 32 and w[1] > w[2] > w[5] > w[10]
    if name == "walker-transfer":
        assert {(r["train_task"], r["task"]) for r in recs if r["model"] == "det"} == {
            (a, b) for a in tasks for b in tasks}
    if name == "replan-interval":
        assert {r["settings"]["planner"]["replan_interval"] for r in recs} == {0.01, 0.02, 0.04, 0.1}
    if name == "disagreement-penalty":  # a zero penalty is left out of the settings (the paper's planner)
        lam = {(r["model"], r["settings"]["planner"].get("disagreement_penalty", 0.0)) for r in recs}
        assert lam == {("true", 0.0)} | {(m, x) for m in ("det", "stoch") for x in (0.0, 0.3, 1.0, 3.0)}
        assert {r["planner"]["disagreement_penalty"] for r in recs if r["model"] == "det"} == {0.0, 0.3, 1.0, 3.0}
    if name == "beta-nll":  # a zero beta is left out of the settings (the paper's NLL, det-vs-stoch's model)
        betas = {(r["model"], (r["settings"]["train"] or {}).get("nll_beta")) for r in recs}
        assert betas == {("true", None), ("det", None), ("stoch", None), ("stoch", 0.5), ("stoch", 1.0)}
    if name == "stoch-multistep":  # H = 1 is the paper's stochastic model, the det-vs-stoch job's
        hs = {(r["model"], (r["settings"]["train"] or {}).get("horizon")) for r in recs}
        assert hs == {("true", None), ("det", 20), ("stoch", 1), ("stoch", 3), ("stoch", 5), ("stoch", 10)}
    if name == "std-head":  # the std head at the default s_max is the paper's (det-vs-stoch's) model
        train = lambda r: r["settings"]["train"] or {}  # noqa: E731
        heads = {(r["model"], train(r).get("std_param"), train(r).get("s_max"), train(r).get("horizon"),
                  train(r).get("activation"), train(r).get("input_noise")) for r in recs}
        # cartpole's det network: swish, no input noise; its stochastic one: relu, 1e-3 (the smoke scale's
        # 2x32 layers over both); the head-against-network pair swaps them and keeps its own fitting
        assert heads == {("true", None, None, None, None, None), ("det", None, 1.0, 20, "swish", 0.0),
                         ("stoch", None, 1.0, 1, "relu", 1e-3), ("stoch", "log-std", 1.0, 1, "relu", 1e-3),
                         ("stoch", "log-std", 0.3, 1, "relu", 1e-3), ("stoch", "log-std", 0.1, 1, "relu", 1e-3),
                         ("stoch", "log-std", 0.1, 5, "relu", 1e-3), ("det", None, 1.0, 20, "relu", 1e-3),
                         ("stoch", "log-std", 0.1, 5, "swish", 0.0)}
        # the det-net head planned on its mean: the same model, evaluated without sampling
        by_setting = {r["setting"]: r for r in recs if r["final"]}
        mean, sampled = (by_setting[f"stoch log-std s_max=0.1 H=5 det-net{m}"] for m in (" mean", ""))
        assert mean["model_path"] == sampled["model_path"]
        assert mean["settings"]["evaluation"]["gaussian_mean"] and "gaussian_mean" not in sampled["settings"]["evaluation"]
    if name == "data-source":  # one dataset per source, each of the scale's transitions
        assert {r["data_source"] for r in recs if r["model"] != "true"} == {"mpc", "learner", "mpc-starts"}
        steps = {}
        for src, suffix in (("mpc", ""), ("learner", "-learner"), ("mpc-starts", "-mpc-starts")):
            meta = json.loads((store / "data" / f"cartpole-swingup-smoke-seed0{suffix}" / "meta.json").read_text())
            assert meta["source"] == src and meta["level_ids"] == list(SMOKE.levels)
            steps[src] = sum(m["n_episodes"] * m["max_steps"] for m in meta["levels"].values())
        assert steps["mpc"] == steps["learner"] == steps["mpc-starts"] == 2 * 2 * 100
        ds = {r["setting"]: r["settings"]["dataset"] for r in recs if r["model"] != "true"}
        assert ds["det mpc"] == ds["stoch mpc"] != ds["det learner"] != ds["det mpc-starts"]
        # every model's MSE also on the sources' test splits pooled, under their pooled variance: here the
        # concatenated mpc and learner test episodes (mpc-starts' 25 steps are shorter than 0.5 s)
        from warpmb.checkpoints import load_checkpoint
        from warpmb.data import Dataset, Episodes
        from warpmb.metrics import multistep_mse
        tests = {src: Dataset.load(store / "data" / f"cartpole-swingup-smoke-seed0{suffix}").split("test")
                 for src, suffix in (("mpc", ""), ("learner", "-learner"), ("mpc-starts", "-mpc-starts"))}
        var = np.concatenate([t.obs.reshape(-1, t.obs.shape[-1]).astype(np.float64) for t in tests.values()]).var(0)
        for r in (r for r in final if r["model"] != "true"):
            assert set(r["mse_pooled_by_source"]) == {"mpc", "learner"} and set(r["mse_pooled_left_out"]) == {"mpc-starts"}
            net, _ = load_checkpoint(r["model_path"], "cpu")
            want = multistep_mse(net, Episodes.concat([tests["mpc"], tests["learner"]]), get_task("cartpole-swingup").base_dt,
                                 0.5, var)
            assert r["mse_pooled"] == pytest.approx(want, rel=1e-5)
    if name == "precision":  # one model per type, planned at each precision (fp32 left out of the settings)
        got = {(r["model"], r["settings"]["evaluation"].get("precision", "fp32")) for r in recs}
        assert got == {("true", "fp32")} | {(m, p) for m in ("det", "stoch") for p in ("fp32", "fp16", "bf16")}
        assert len({r["model_path"] for r in recs if r["model"] == "det"}) == 1
        assert len({r["eval_dir"] for r in recs if r["model"] == "det"}) == 3  # the final model at 3 precisions
    # a second run finds every job done and runs nothing
    mtimes = {p: p.stat().st_mtime_ns for p in (store / "records" / name).glob("*/*.json")}
    assert ablate.main([name, "--tasks", *tasks, *COMMON, "--out", str(store)]) == 0
    assert f"({len(pairs)} done, 0 to run)" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes


def test_a_data_source_job_collects_its_pooled_mse_datasets_before_it_trains(tmp_path, monkeypatch):
    """A job of one picked source collects the experiment's other sources' datasets (its pooled MSE's)
    beside the trainings, before its own, not later beside the evaluations."""
    from warpmb import jobs as jobs_mod
    (job,) = plan_jobs(EXPERIMENTS["data-source"], ("cartpole-swingup",), 1, SMOKE, tmp_path, "cpu",
                       settings=["det mpc"])
    calls = []
    monkeypatch.setattr(jobs_mod, "ensure_dataset",
                        lambda st, task, sc, dev, source="mpc", *a: calls.append(source) or 0.0)
    monkeypatch.setattr(jobs_mod.Dataset, "load", staticmethod(lambda *a, **k: None))
    monkeypatch.setattr(jobs_mod, "train", lambda *a, **k: calls.append("train"))
    jobs_mod._train(job, Store(tmp_path), {}, False)
    assert calls == ["mpc", "learner", "mpc-starts", "train"]


def test_a_source_whose_data_cannot_be_had_is_left_out_of_the_pooled_mse(store, monkeypatch, capsys):
    """The pooled test MSE of a data-source model goes on without a dataset that cannot be collected (a
    learner round that diverged): that source is named in mse_pooled_missing, the others are pooled."""
    from warpmb import jobs as jobs_mod
    from warpmb.train import TrainingDiverged
    assert ablate.main(["data-source", *CARTPOLE, *COMMON, "--settings", "det mpc", "det learner",
                        "--out", str(store)]) == 0
    capsys.readouterr()
    job = next(j for j in plan_jobs(EXPERIMENTS["data-source"], ("cartpole-swingup",), 1, SMOKE, store, "cpu")
               if j.setting.label == "det mpc")
    real = jobs_mod.ensure_dataset

    def ensure(st, task, scale, device, source="mpc", *args):
        if source == "learner":
            raise TrainingDiverged("training stopped: non-finite loss at update 3")
        return real(st, task, scale, device, source, *args)
    monkeypatch.setattr(jobs_mod, "ensure_dataset", ensure)
    ckpt = jobs_mod.list_snapshots(job.model_path())[SMOKE.updates]
    got = jobs_mod._pooled_test_mse(job, Store(store), ckpt, "cpu")
    assert "non-finite loss" in got["mse_pooled_missing"]["learner"]
    # the diverging round is not trained again by the next job of the process that pools it
    monkeypatch.setattr(jobs_mod, "ensure_dataset", lambda st, task, scale, device, source="mpc", *args:
                        pytest.fail(f"{source} collected again") if source == "learner" else 0.0)
    assert "non-finite loss" in jobs_mod._ensure_test_datasets(job, Store(store))["learner"]
    monkeypatch.setattr(jobs_mod, "ensure_dataset", ensure)
    assert set(got["mse_pooled_by_source"]) == {"mpc"} and set(got["mse_pooled_left_out"]) == {"mpc-starts"}
    assert got["mse_pooled_sources"] == ["mpc", "learner", "mpc-starts"]  # what was planned
    # any other failure becomes mse_pooled_error (the evaluation's record is still written)
    import warpmb.metrics as metrics_mod

    def broken(*args, **kwargs):
        raise RuntimeError("CUDA out of memory")
    monkeypatch.setattr(metrics_mod, "pooled_multistep_mse", broken)
    got = jobs_mod._pooled_test_mse(job, Store(store), ckpt, "cpu")
    assert got["mse_pooled_error"] == "RuntimeError: CUDA out of memory" and "mse_pooled" not in got


def test_the_report_of_the_smoke_store(store):
    """Runs after the experiments (file order): every experiment gets its figures and index entry."""
    if not (store / "records").is_dir():
        pytest.skip("needs the experiment runs of this module")
    index = report.report(store)
    text = index.read_text()
    for name, exp in EXPERIMENTS.items():
        if not (store / "records" / name).is_dir():
            continue
        assert f"## {name} (smoke scale)" in text
        for kind in exp.plots:
            stem = f"{name}-smoke-{kind}"
            f = index.parent / (f"{stem}.md" if kind == "table" else f"{stem}.png")
            assert f.is_file() and f.stat().st_size > (200 if kind == "table" else 5000), f
            assert f"{stem}." in text
    if (store / "records" / "walker-transfer").is_dir():
        table = (index.parent / "walker-transfer-smoke-table.md").read_text()
        assert "| walker-stand | deterministic ensemble | **" in table and "| - | true model |" in table


def _final_records(root):
    return sorted((root / "records").glob("*/*/*.json")) if (root / "records").is_dir() else []


def test_a_killed_run_resumes_without_redoing_finished_jobs(tmp_path, data_root):
    out = tmp_path / "store"
    cmd = [sys.executable, "-m", "warpmb.ablate", "det-vs-stoch", *CARTPOLE, *COMMON, "--out", str(out),
           "--data-root", str(data_root)]
    finals = lambda: [p for p in _final_records(out)  # noqa: E731
                      if p.name in ("true.json", f"u{SMOKE.updates:08d}.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while len(finals()) < 2 and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = finals()
    assert len(done) >= 2, proc.stderr.read()[-3000:]
    before = {p: p.stat().st_mtime_ns for p in _final_records(out)}
    finished_models = {Path(json.loads(p.read_text())["model_path"]).parent for p in done
                       if json.loads(p.read_text())["model_path"]}
    models = {p: p.stat().st_mtime_ns for d in finished_models for p in d.glob("*.pt")}
    assert models
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    n_done = len({p.parent for p in done})
    assert f"3 jobs ({n_done} done, {3 - n_done} to run)" in r.stderr
    after = {p: p.stat().st_mtime_ns for p in _final_records(out)}
    assert all(after[p] == t for p, t in before.items())  # finished jobs' records are not rewritten
    assert len(finals()) == 3
    for p, t in models.items():  # nor are their models trained again
        assert p.stat().st_mtime_ns == t, p


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_stops_a_process_pool_at_once_and_says_how_to_resume(tmp_path, data_root, how):
    """Ctrl-C (SIGINT to the process group) or SIGTERM to the parent alone (``kill PID`` of a run in the
    background, which ignores SIGINT) during the pool's trainings: the workers stop with the parent (they
    do not fail their job and take the next one), which names what is stored; exit code 130 or 143."""
    out = tmp_path / "store"
    cmd = [sys.executable, "-m", "warpmb.ablate", "replan-interval", *CARTPOLE, "--seeds", "4", "--scale", "smoke",
           "--device", "cpu", "--no-progress", "--workers", "2", "--out", str(out), "--data-root", str(data_root)]
    sigint = signal.SIG_DFL if how == "ctrl-c" else signal.SIG_IGN  # as in a terminal's foreground / background
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,  # its own process group, as a terminal's job
                            preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))
    lines = []
    for line in proc.stderr:  # the first model trained: the pool and its workers are up
        lines.append(line)
        if "model trained" in line:
            break
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)
    t0 = time.time()
    err = "".join(lines) + proc.communicate(timeout=60)[1]
    assert proc.returncode == (130 if how == "ctrl-c" else 143), err[-3000:]
    assert time.time() - t0 < 20, err[-3000:]  # not after the queued trainings
    said = "interrupted after" if how == "ctrl-c" else "stopped by SIGTERM after"
    assert f"warpmb.ablate: {said}" in err and "jobs done and stored" in err
    assert "run the same command again" in err and "Traceback" not in err
    with pytest.raises(ProcessLookupError):  # no worker left behind
        for _ in range(100):
            os.killpg(proc.pid, 0)
            time.sleep(0.1)


def test_a_process_pool_shares_the_store(tmp_path, data_root, capsys):
    out = tmp_path / "store"
    argv = ["replan-interval", *CARTPOLE, *COMMON, "--workers", "2", "--out", str(out), "--data-root", str(data_root)]
    assert ablate.main(argv) == 0
    recs = _records(out, "replan-interval")
    assert len(recs) == 12 and all(r["final"] for r in recs)
    # the two learned model types are trained once each and shared by the four replan intervals
    assert len(list((out / "models").iterdir())) == 2
    assert len({r["host"] + str(r.get("model_path")) for r in recs if r["model"] == "det"}) == 1
    # every model was trained before the first record (the true model's too) was written
    models = [p.stat().st_mtime_ns for p in (out / "models").glob("*/model.pt")]
    records = [p.stat().st_mtime_ns for p in (out / "records").glob("**/*.json")]
    assert len(models) == 2 and max(models) <= min(records)
    assert capsys.readouterr().err.count(": model trained (") == 2


def test_a_record_keeps_the_data_levels_read_before_its_evaluation(tmp_path, data_root, monkeypatch):
    """The record's dataset_returns are read once the model is trained: a data folder that goes away during
    the evaluation (minutes on a real run) does not cost the evaluated record."""
    import shutil

    from warpmb import jobs
    data = tmp_path / "data"
    shutil.copytree(data_root, data)
    meta = json.loads(next(data.glob("*/meta.json")).read_text())
    real = jobs.evaluate

    def evaluate_then_lose_the_data(*args, **kwargs):
        summary = real(*args, **kwargs)
        for m in data.glob("*/meta.json"):
            m.rename(m.with_suffix(".gone"))
        return summary

    monkeypatch.setattr(jobs, "evaluate", evaluate_then_lose_the_data)
    out = tmp_path / "store"
    argv = ["det-vs-stoch", *CARTPOLE, *COMMON, "--settings", "det", "--snapshot-every", "30",  # one evaluation
            "--out", str(out), "--data-root", str(data)]
    assert ablate.main(argv) == 0
    (rec,) = _records(out, "det-vs-stoch")
    assert rec["status"] == "ok" and rec["dataset_returns"] == {
        lv: {"mean": m["return_mean"], "max": m["return_max"]} for lv, m in meta["levels"].items()}
    assert rec["data_path"] == str(next(data.glob("*/meta.gone")).parent.resolve())  # where report finds its levels


def test_the_ray_backend_on_a_local_instance(tmp_path, data_root, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "store"
    argv = ["det-vs-stoch", *CARTPOLE, *COMMON, "--backend", "ray", "--out", str(out), "--data-root", str(data_root)]
    assert ablate.main(argv) == 0
    recs = _records(out, "det-vs-stoch")
    assert sorted(r["checkpoint"] for r in recs if r["final"]) == ["true", "u00000030", "u00000030"]
    assert "3 of 3 jobs done" in capsys.readouterr().err


@pytest.mark.parametrize("argv,message", [
    (["pendulum-sweep"], "unknown experiment 'pendulum-sweep'; known: det-vs-stoch, multistep-horizon"),
    (["det-vs-stoch", "--tasks", "acrobot-swingup"], "unknown task 'acrobot-swingup'; known tasks: cartpole-swingup"),
    (["walker-transfer", "--tasks", "cartpole-swingup"],
     "--tasks cartpole-swingup does not apply to walker-transfer; allowed: walker-stand, walker-walk, walker-run"),
    (["det-vs-stoch", "--seeds", "0"], "--seeds 0 is not allowed; it must be an integer >= 1"),
    (["det-vs-stoch", "--scale", "huge"], "unknown scale 'huge'; known: smoke, small, medium, paper"),
    (["det-vs-stoch", "--backend", "slurm"], "--backend 'slurm' is not known; allowed: local, ray"),
    (["det-vs-stoch", "--address", "10.0.0.1:6379"], "--address 10.0.0.1:6379 goes with --backend ray"),
    (["det-vs-stoch", "--backend", "ray", "--workers", "2"], "--workers goes with --backend local"),
    (["det-vs-stoch", "--gpu-share", "0.5"], "--gpu-share goes with --backend ray"),
    (["det-vs-stoch", "--workers", "0"], "--workers 0 is not allowed"),
    (["det-vs-stoch", "--train-workers", "4"], "--train-workers goes with a pool (--workers N, N > 1)"),
    (["det-vs-stoch", "--train-cuda-graph"], "--train-cuda-graph needs --device cuda, not cpu"),
    (["det-vs-stoch", "--device", "tpu"], "--device 'tpu' is not valid; allowed: cpu, cuda, cuda:N"),
    (["det-vs-stoch", "--learned-backend", "jax"], "--learned-backend 'jax' is not known; allowed:"),
    (["det-vs-stoch", "--data-root", "/nonexistent/data"], "--data-root /nonexistent/data is not a directory"),
    (["det-vs-stoch", "--tasks", "cartpole-swingup", "cartpole-swingup"], "lists a task twice"),
    (["det-vs-stoch", "--scale", "small", "--snapshot-every", "5000"],
     "--snapshot-every 5000 is not allowed at small scale: it must divide its 12000 updates and be a multiple of"),
    (["det-vs-stoch", "--train-only", "--dry-run"], "--train-only and --dry-run exclude each other"),
    (["det-vs-stoch", "--settings", "bayes"], "--settings 'bayes' is not a setting of det-vs-stoch for these "
                                              "tasks; allowed: true, det, stoch"),
])
def test_bad_command_lines_are_refused_before_any_job_starts(tmp_path, capsys, argv, message):
    out = tmp_path / "store"
    with pytest.raises(SystemExit) as e:
        ablate.main([*argv, "--out", str(out)] + ([] if "--device" in argv else ["--device", "cpu"]))
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_data_root_of_another_task_is_refused(tmp_path, data_root, capsys):
    root = tmp_path / "data"
    (root / "finger-spin").mkdir(parents=True)
    meta = json.loads((data_root / "cartpole-swingup-smoke-seed0" / "meta.json").read_text())
    (root / "finger-spin" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(SystemExit) as e:
        ablate.main(["det-vs-stoch", "--tasks", "finger-spin", *COMMON, "--data-root", str(root),
                     "--out", str(tmp_path / "store")])
    assert e.value.code == 2
    assert "holds task 'cartpole-swingup', not 'finger-spin'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ablate.main(["det-vs-stoch", "--tasks", "walker-walk", *COMMON, "--data-root", str(root),
                     "--out", str(tmp_path / "store")])
    assert "no dataset of walker-walk" in capsys.readouterr().err
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize("name,labels", [
    ("beta-nll", ("det", "stoch beta=0")),
    ("stoch-multistep", ("det", "stoch H=1")),
    ("disagreement-penalty", ("det penalty=0", "stoch penalty=0")),
    ("precision", ("det fp32", "stoch fp32")),
    ("std-head", ("det", "stoch std")),
])
@pytest.mark.parametrize("task", BEYOND_TASKS)
def test_the_paper_settings_of_later_experiments_reuse_the_det_vs_stoch_models(tmp_path, name, labels, task):
    """Their paper settings train exactly det-vs-stoch's models, so one store trains them once."""
    plan = lambda exp: {j.setting.label: j for j in plan_jobs(  # noqa: E731
        EXPERIMENTS[exp], (task,), 1, SCALES["small"], tmp_path, "cpu") if j.learned}
    base, other = plan("det-vs-stoch"), plan(name)
    for model, label in zip(("det", "stoch"), labels):
        assert other[label].model_path() == base[model].model_path()
    trainings = {(j.setting.model, j.setting.network_of, tuple(sorted(j.setting.train.items())))
                 for j in other.values()}
    assert len({j.model_path() for j in other.values()}) == len(trainings)  # one model per training


def test_network_of_trains_the_other_model_types_network_with_the_models_own_fitting(tmp_path):
    """std-head's head-against-network pair on finger: the det ensemble with the stochastic one's network
    (2x512 elu, input noise 1e-3) and the det fitting (H = 5); the capped log-std head with det's (4x512
    swish, 1e-2) and its own fitting (the Gaussian head, H = 5)."""
    jobs = {j.setting.label: j for j in plan_jobs(EXPERIMENTS["std-head"], ("finger-spin",), 1, SCALES["small"],
                                                  tmp_path, "cpu") if j.learned}
    def net(label):
        m = jobs[label].train_config().model
        return m.hidden_layers, m.hidden_units, m.activation, m.input_noise

    det, stoch = net("det"), net("stoch std")
    assert det == (4, 512, "swish", 1e-2) and stoch == (2, 512, "elu", 1e-3)
    assert net("det stoch-net") == stoch and net("stoch log-std s_max=0.1 H=5 det-net") == det
    swapped = jobs["det stoch-net"].train_config()
    assert (swapped.model_type, swapped.model.multistep_horizon) == ("det", 5)
    capped = jobs["stoch log-std s_max=0.1 H=5 det-net"].train_config()
    assert (capped.model_type, capped.model.multistep_horizon, capped.model.s_max) == ("stoch", 5, 0.1)
    mean = jobs["stoch log-std s_max=0.1 H=5 det-net mean"]  # the same model, planned on its mean
    assert mean.model_path() == jobs["stoch log-std s_max=0.1 H=5 det-net"].model_path()
    assert mean.eval_dir("u00012000") != jobs["stoch log-std s_max=0.1 H=5 det-net"].eval_dir("u00012000")
    assert len({j.model_path() for j in jobs.values()}) == sum(not j.setting.gaussian_mean for j in jobs.values())
    with pytest.raises(ValueError, match="gaussian_mean plans a stochastic ensemble's mean; model 'det' has none"):
        Setting("x", "det", gaussian_mean=True)
    with pytest.raises(ValueError, match="network_of 'mlp' needs a learned model and one of det, stoch"):
        Setting("x", "det", network_of="mlp")
    with pytest.raises(ValueError, match="network_of 'det' needs a learned model"):
        Setting("x", "true", network_of="det")


def test_help_lists_every_experiment_with_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        ablate.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name, exp in EXPERIMENTS.items():
        assert f"  {name}" in out and exp.doc[:30] in " ".join(out.split())


def test_paper_scale_prints_its_compute_before_it_starts(tmp_path, capsys):
    assert ablate.main(["det-vs-stoch", "--scale", "paper", "--device", "cpu", "--dry-run",
                        "--out", str(tmp_path / "s")]) == 0
    err = capsys.readouterr().err
    # 5 domains x (true, det, stoch) x 5 seeds; 5 x 2 x 5 models of 100k updates; 500 episodes per task
    assert "det-vs-stoch at paper scale: 75 jobs (0 done, 75 to run)" in err
    assert "5 datasets to collect" in err and "50 models (5,000,000 updates)" in err
    assert not (tmp_path / "s").exists()


def test_snapshot_every_sets_the_evaluated_snapshots(tmp_path, capsys):
    common = ["det-vs-stoch", "--tasks", "cartpole-swingup", "--seeds", "1", "--settings", "det", "--scale", "small",
              "--device", "cpu", "--dry-run", "--out", str(tmp_path / "s")]
    assert ablate.main(common) == 0
    assert "4 evaluation episodes" in capsys.readouterr().err  # the scale's 2 snapshots x 2 episodes
    assert ablate.main([*common, "--snapshot-every", "12000"]) == 0
    assert "2 evaluation episodes" in capsys.readouterr().err  # the final model only


def test_snapshot_every_runs_the_final_snapshot_only(tmp_path, data_root, capsys):
    out = tmp_path / "store"
    assert ablate.main(["det-vs-stoch", *CARTPOLE, *COMMON, "--settings", "det", "--snapshot-every", "30",
                        "--data-root", str(data_root), "--out", str(out)]) == 0
    (rec,) = _records(out, "det-vs-stoch")  # one record: the final model's (the scale's own: 15 and 30)
    assert rec["final"] and rec["checkpoint"] == "u00000030" and rec["settings"]["snapshot_every"] == 30
    assert rec["job_id"] == "smoke-cartpole-swingup-det-seed0-snap30" and rec["scale"] == "smoke"
    assert ablate.main(["det-vs-stoch", *CARTPOLE, *COMMON, "--settings", "det", "--data-root", str(data_root),
                        "--out", str(out)]) == 0  # the scale's snapshots: another job beside it, nothing replaced
    recs = {(r["job_id"], r["checkpoint"]) for r in _records(out, "det-vs-stoch")}
    assert recs == {("smoke-cartpole-swingup-det-seed0-snap30", "u00000030"),
                    ("smoke-cartpole-swingup-det-seed0", "u00000015"), ("smoke-cartpole-swingup-det-seed0", "u00000030")}
    assert ablate.main(["det-vs-stoch", *CARTPOLE, *COMMON, "--settings", "det", "--snapshot-every", "15",
                        "--data-root", str(data_root), "--dry-run", "--out", str(out)]) == 0  # the scale's own interval is the scale's own job
    err = capsys.readouterr().err
    assert "1 jobs (1 done, 0 to run)" in err and "left to run" not in err
    assert ablate.main(["det-vs-stoch", *CARTPOLE, *COMMON[2:], "--seeds", "2", "--settings", "det",
                        "--snapshot-every", "30", "--data-root", str(data_root), "--dry-run", "--out", str(out)]) == 0
    err = capsys.readouterr().err  # seed 0 done, seed 1 to run: what is left is counted apart from the whole
    assert "2 jobs (1 done, 1 to run)" in err and "(all jobs): 0 datasets to collect" in err
    assert "2 models (60 updates; 1 already trained)" in err
    assert "left to run (1 jobs): 0 datasets to collect" in err and "1 models (30 updates), " in err


def test_settings_selects_part_of_the_grid(tmp_path, capsys):
    assert ablate.main(["det-vs-stoch", "--tasks", "cartpole-swingup", "--seeds", "2", "--settings", "det", "stoch",
                        "--device", "cpu", "--dry-run", "--out", str(tmp_path / "s")]) == 0
    err = capsys.readouterr().err
    assert "4 jobs (0 done, 4 to run)" in err and "-true-" not in err


def test_train_only_trains_every_model_and_the_same_command_evaluates_them(tmp_path, data_root, capsys):
    out = tmp_path / "store"
    argv = ["det-vs-stoch", *CARTPOLE, *COMMON, "--data-root", str(data_root), "--out", str(out)]
    assert ablate.main([*argv, "--train-only"]) == 0
    assert "2 of 2 models trained" in capsys.readouterr().err
    assert not _final_records(out)  # nothing evaluated, not even the true model
    models = {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/*.pt")}
    assert len({p.parent for p in models}) == 2
    assert ablate.main(argv) == 0
    recs = _records(out, "det-vs-stoch")
    assert sorted(r["checkpoint"] for r in recs if r["final"]) == ["true", "u00000030", "u00000030"]
    assert ": model trained (" not in capsys.readouterr().err
    for p, t in models.items():  # the evaluations used the models as trained, not trained again
        assert p.stat().st_mtime_ns == t, p


def test_experiments_name_the_sources_and_precisions_the_code_knows():
    """experiments keeps its own copies (it imports neither collect nor the kernels): they must agree."""
    from warpmb import collect, experiments
    from warpmb.backends import learned
    from warpmb.kernels import rollout
    assert experiments.DATA_SOURCES == collect.SOURCES
    assert experiments.PRECISIONS == rollout.PRECISIONS == learned.PRECISIONS
    with pytest.raises(ValueError, match="precision 'fp16' applies to a learned model"):
        experiments.Setting("true", "true", precision="fp16")
    with pytest.raises(ValueError, match="precision 'int8' is not known; allowed: fp32, tf32, fp16, bf16"):
        experiments.Setting("det int8", "det", precision="int8")
