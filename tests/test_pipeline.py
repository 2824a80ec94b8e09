"""collect -> train -> evaluate with the learned model, end to end at a tiny scale (CPU)."""

import json

import numpy as np
import pytest

from warpmb import collect, evaluate, train
from warpmb.diagnose import mse_by_dim, plan_disagreement, summarize_runs


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    data, ckpt = root / "data", root / "model.pt"
    assert collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(data), "--episodes", "4",
                         "--levels", "0,1", "--max-steps", "60", "--envs", "2", "--device", "cpu",
                         "--no-progress"]) == 0
    assert train.main(["--task", "cartpole-swingup", "--data", str(data), "--out", str(ckpt), "--ensemble", "2",
                       "--hidden-units", "16", "--horizon", "2", "--updates", "40", "--batch-size", "32",
                       "--device", "cpu", "--no-progress"]) == 0
    return root, data, ckpt


@pytest.mark.parametrize("backend", ["torch", "warp", "warp-graph"])
def test_evaluate_plans_with_a_checkpoint(checkpoint, backend):
    root, data, ckpt = checkpoint
    out = root / f"eval-{backend}"
    assert evaluate.main(["--task", "cartpole-swingup", "--model", str(ckpt), "--backend", backend, "--episodes", "2",
                          "--envs", "2", "--max-steps", "4", "--device", "cpu", "--out", str(out),
                          "--particles", "8", "--no-progress"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["model"] == str(ckpt) and s["backend"] == backend and s["planner"]["plan_dt"] == 0.01
    assert np.isfinite(s["mse"]) and s["mse"] > 0 and s["mse_data"] == str(data)
    assert len(s["mse_per_dim"]) == 5 and np.mean(s["mse_per_dim"]) == pytest.approx(s["mse"])  # cartpole's 5 obs dims
    if backend == "torch":  # the same metric on the training episodes (every 4th start)
        from warpmb.data import Dataset
        from warpmb.metrics import multistep_mse
        model, info = train.load_checkpoint(ckpt, "cpu")
        ds = Dataset.load(data)
        want = multistep_mse(model, ds.split("train"), ds.base_dt, 0.5, info["obs_var"], stride=4)
        np.testing.assert_allclose(s["mse_train"], want, rtol=1e-6)
        assert s["mse_train"] != s["mse"]
    assert s["reward_discrepancy_mean"] is not None and s["n_diverged"] == 0
    assert len(s["episodes"]) == 2


def test_checkpoint_of_another_task_is_refused(checkpoint, tmp_path):
    _, _, ckpt = checkpoint
    with pytest.raises(ValueError, match="trained for 'cartpole-swingup', not 'walker-walk'"):
        from warpmb.tasks import get_task
        from warpmb.config import paper_planner
        evaluate.evaluate(get_task("walker-walk"), paper_planner("walker"), episodes=1, n_envs=1, seed=0,
                          max_steps=1, device=__import__("torch").device("cpu"),
                          model=evaluate.ModelChoice("torch", ckpt), out=tmp_path)


def test_learned_backend_names_are_checked(checkpoint, tmp_path, capsys):
    _, _, ckpt = checkpoint
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "cartpole-swingup", "--model", str(ckpt), "--backend", "mujoco-c", "--device", "cpu",
                       "--out", str(tmp_path)])
    assert e.value.code == 2 and "allowed: warp-graph, warp, torch, torch-graph" in capsys.readouterr().err


def test_gaussian_mean_plans_a_stochastic_checkpoint_with_its_mean(checkpoint, tmp_path, capsys, monkeypatch):
    """--gaussian-mean: part of the settings (its own hash: a folder of sampled episodes refuses it), the same
    multi-step MSE as sampling (that metric rolls out the mean), and refused for a deterministic model."""
    root, data, det_ckpt = checkpoint
    ckpt = tmp_path / "stoch.pt"
    assert train.main(["--task", "cartpole-swingup", "--data", str(data), "--out", str(ckpt), "--model", "stoch",
                       "--ensemble", "2", "--hidden-units", "16", "--updates", "20", "--batch-size", "32",
                       "--device", "cpu", "--no-progress"]) == 0
    base = ["--task", "cartpole-swingup", "--model", str(ckpt), "--backend", "warp", "--episodes", "1",
            "--max-steps", "3", "--device", "cpu", "--particles", "8", "--no-progress", "--out", str(tmp_path / "e")]
    assert evaluate.main(base) == 0
    sampled = json.loads((tmp_path / "e" / "summary.json").read_text())
    capsys.readouterr()
    heads = []
    make = evaluate.make_learned_dynamics
    monkeypatch.setattr(evaluate, "make_learned_dynamics", lambda net, *a, **k: heads.append(net.head) or make(net, *a, **k))
    with pytest.raises(SystemExit) as e:  # the folder holds the sampling run's episodes (issue 41)
        evaluate.main([*base, "--gaussian-mean"])
    assert e.value.code == 2 and "gaussian_mean (unset) there, True now" in capsys.readouterr().err
    assert evaluate.main([*base, "--gaussian-mean", "--overwrite"]) == 0
    assert heads == ["deterministic"]  # the planner got the mean model, not the Gaussian one
    assert "resuming" not in capsys.readouterr().err
    mean = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert mean["gaussian_mean"] is True and "gaussian_mean" not in sampled
    assert mean["settings_hash"] != sampled["settings_hash"]
    assert mean["mse"] == pytest.approx(sampled["mse"], rel=1e-4)
    with pytest.raises(SystemExit) as e:
        evaluate.main([*base[:3], str(det_ckpt), *base[4:], "--gaussian-mean"])
    assert e.value.code == 2 and "--gaussian-mean needs a stochastic (Gaussian) checkpoint" in capsys.readouterr().err


def test_the_mse_by_dimension_tool_reads_a_checkpoint(checkpoint, capsys):
    """python -m warpmb.diagnose mse_by_dim prints warpmb.metrics' per-dimension MSE, grouped by cartpole's
    fields."""
    root, data, ckpt = checkpoint
    assert mse_by_dim.main([str(ckpt), "--data", str(data), "--stride", "1"]) == 0
    line = capsys.readouterr().out.strip()
    from warpmb.data import Dataset
    from warpmb.metrics import multistep_mse_detail
    model, info = train.load_checkpoint(ckpt, "cpu")
    ds = Dataset.load(data)
    r = multistep_mse_detail(model, ds.split("test"), ds.base_dt, 0.5, info["obs_var"])
    assert f"MSE {r.mse:.4g} over {r.n_starts} starts" in line
    assert "; position " + " ".join(f"{v:.3g}" for v in r.per_dim[:3]) + "; velocity " in line


def test_summarize_runs_tabulates_a_run_folder(checkpoint, tmp_path, capsys):
    """python -m warpmb.diagnose summarize_runs on the layout scripts/learned-models.sh writes: a row per
    collected level, per checkpoint and per evaluation."""
    root, data, ckpt = checkpoint
    runs = tmp_path / "runs"
    (runs / "data").mkdir(parents=True)
    (runs / "data" / "cartpole-swingup").symlink_to(data)
    (runs / "models").mkdir()
    (runs / "models" / "cartpole-swingup-det-s0.pt").symlink_to(ckpt)
    assert evaluate.main(["--task", "cartpole-swingup", "--model", str(ckpt), "--backend", "torch", "--episodes", "1",
                          "--envs", "1", "--max-steps", "4", "--device", "cpu", "--particles", "8", "--no-progress",
                          "--out", str(runs / "eval" / "cartpole-swingup-det-s0")]) == 0
    capsys.readouterr()
    assert summarize_runs.main([str(runs), "--out", str(tmp_path / "runs.md")]) == 0
    out = capsys.readouterr().out
    assert out == (tmp_path / "runs.md").read_text() + "\n"
    lines = out.splitlines()
    assert [ln.split(" | ")[:3] for ln in lines if ln.startswith("| cartpole-swingup | ")] == [
        ["| cartpole-swingup", "0", "2 x 60"], ["| cartpole-swingup", "1", "2 x 60"]]
    assert any(ln.startswith("| cartpole-swingup-det-s0 | 40 | ") for ln in lines)  # 40 updates
    assert any(ln.startswith("| cartpole-swingup-det-s0 | 1 x 4 | ") for ln in lines)  # 1 episode of 4 steps
    with pytest.raises(SystemExit) as e:
        summarize_runs.main([str(tmp_path / "none")])
    assert e.value.code == 2 and "is not a directory" in capsys.readouterr().err


def test_the_plan_disagreement_tool_reads_a_checkpoint_and_an_episode(checkpoint, tmp_path, capsys):
    """python -m warpmb.diagnose plan_disagreement: the planner's ranking returns are the members' mean,
    the members disagree (two independently initialised members), and the CLI prints one line per step
    or names a step outside the episode."""
    from warpmb.backends import make_learned_dynamics
    from warpmb.config import paper_planner
    from warpmb.data import Dataset
    from warpmb.tasks import get_task
    root, data, ckpt = checkpoint
    model, info = train.load_checkpoint(ckpt, "cpu")
    task = get_task("cartpole-swingup")
    cfg = paper_planner("cartpole").replace(plan_dt=float(info["dt"]), n_particles=16, n_elites=4)
    obs = Dataset.load(data).split("train").obs[0]  # (T + 1, 5) one episode's observations
    d = plan_disagreement.disagreement_at(make_learned_dynamics(model, task, "torch"), task, cfg, obs[3], warm=2)
    m = d["member_returns"]
    assert m.shape == (2, 16) and np.isfinite(m).all() and np.isfinite(d["plan_return"])
    np.testing.assert_allclose(d["returns"], m.mean(0), rtol=1e-5, atol=1e-5)
    assert (m.std(0) > 0).all()
    episode = tmp_path / "episode_0.npz"
    np.savez(episode, observations=obs)
    assert plan_disagreement.main([str(ckpt), str(episode), "--steps", "0,3", "--warm", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["step 0", "step 3"] and "corr(mean, std)" in lines[0]
    with pytest.raises(SystemExit) as e:
        plan_disagreement.main([str(ckpt), str(episode), "--steps", f"0,{len(obs)}"])
    assert e.value.code == 2 and f"--steps [{len(obs)}] outside the episode's 0..{len(obs) - 1}" in capsys.readouterr().err


def test_plan_disagreement_true_replays_an_evaluation_and_scores_sequences_with_c_mujoco(checkpoint, tmp_path,
                                                                                         capsys):
    """python -m warpmb.diagnose plan_disagreement --true: the replay in dm_control reproduces the stored
    observations, C MuJoCo's rollout of the episode's own actions from the replayed start gives the
    rewards the episode recorded, a wrong seed is refused, and the CLI adds one line of true returns per
    step."""
    import torch

    from warpmb.tasks import get_task
    root, data, ckpt = checkpoint
    out = tmp_path / "eval"
    assert evaluate.main(["--task", "cartpole-swingup", "--model", str(ckpt), "--episodes", "1", "--envs", "1",
                          "--max-steps", "6", "--seed", "3", "--device", "cpu", "--out", str(out),
                          "--particles", "8", "--no-progress"]) == 0
    task, episode = get_task("cartpole-swingup"), dict(np.load(out / "episode_0.npz"))
    states = plan_disagreement.replay_states(task, episode, 3, [0, 2, 6])
    assert sorted(states) == [0, 2, 6]
    np.testing.assert_allclose(states[6][2], episode["observations"][6], rtol=0, atol=1e-6)
    actions = torch.tensor(episode["actions"][2:6][None, None], dtype=torch.float32)  # (1, 1, 4, act_dim)
    from warpmb.backends import make_true_dynamics
    true_model = make_true_dynamics("mujoco-c", task, task.control_dt, "cpu")
    true, true_obs = plan_disagreement.true_rollout(true_model, states[2], actions)
    # the stored actions are float64; float32 here moves the rewards by ~1e-7
    np.testing.assert_allclose(true, [episode["rewards"][2:6].sum()], rtol=0, atol=1e-4)
    np.testing.assert_allclose(true_obs[0], episode["observations"][3:7], rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="does not reset episode 0"):
        plan_disagreement.replay_states(task, episode, 4, [2])
    capsys.readouterr()  # evaluate's summary
    assert plan_disagreement.main([str(ckpt), str(out / "episode_0.npz"), "--steps", "1,4", "--warm", "1",
                                   "--true"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["step 1", "  true", "step 4", "  true"]
    assert "corr(true, std)" in lines[1] and "lambda 0: " in lines[1] and " 3: " in lines[1]
    assert plan_disagreement.main([str(ckpt), str(out / "episode_0.npz"), "--steps", "2", "--warm", "1", "--true",
                                   "--field", "velocity"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and lines[2].startswith("  velocity (mean over its dims) now ")
    assert "predicted" in lines[2] and "true" in lines[2]
    assert plan_disagreement.first_ranked(np.array([1.0, np.nan, 3.0, 2.0]), np.array([0.0, 0.0, 1.0, 0.0]), 0.0) == 2
    assert plan_disagreement.first_ranked(np.array([1.0, np.nan, 3.0, 2.0]), np.array([0.0, 0.0, 1.0, 0.0]), 3.0) == 3
    for bad, msg in ((["--true", "--field", "height"], "'height': cartpole-swingup has no observation field"),
                     (["--field", "velocity"], "--field needs --true"),
                     (["--eval-seed", "3"], "--eval-seed needs --true"),
                     (["--true", "--eval-seed", "4"], "does not reset episode 0 to its stored qpos0")):
        with pytest.raises(SystemExit) as e:
            plan_disagreement.main([str(ckpt), str(out / "episode_0.npz"), "--steps", "2", *bad])
        assert e.value.code == 2 and msg in capsys.readouterr().err
    bare = tmp_path / "bare" / "episode_0.npz"  # no summary.json beside it, observations only
    bare.parent.mkdir()
    np.savez(bare, observations=episode["observations"])
    for extra, msg in (([], "--true needs --eval-seed: no seed in"),
                       (["--eval-seed", "3"], "lacks ['index', 'qpos0', 'actions']; it needs an evaluation's")):
        with pytest.raises(SystemExit) as e:
            plan_disagreement.main([str(ckpt), str(bare), "--steps", "2", "--true", *extra])
        assert e.value.code == 2 and msg in capsys.readouterr().err


def test_the_plan_precision_tool_ranks_the_same_sequences_at_each_precision(checkpoint, capsys):
    """python -m warpmb.diagnose plan_precision: fp32 against itself moves nothing (the sequences are
    shared), fp16 and bf16 move the returns a little and keep the ranking (a tiny model: rank
    correlation > 0.9); the regret is >= 0 and 0 wherever the first-ranked sequence is the same; the
    Warp rollout gives the same picture; the CLI prints a table and refuses a precision it cannot
    compare or a level the dataset lacks (exit code 2)."""
    from warpmb.config import paper_planner
    from warpmb.data import Dataset
    from warpmb.diagnose import plan_precision
    from warpmb.tasks import get_task
    root, data, ckpt = checkpoint
    model, info = train.load_checkpoint(ckpt, "cpu")
    task = get_task("cartpole-swingup")
    cfg = paper_planner("cartpole").replace(plan_dt=float(info["dt"]), n_particles=32, n_elites=4)
    ds = Dataset.load(data)
    obs = plan_precision.draw_states(ds, 6, sorted(ds.levels), seed=1)
    assert obs.shape == (6, 5) and obs.dtype == np.float32
    one = Dataset(ds.task, ds.base_dt, {0: ds.levels[0].select([0]), 1: ds.levels[1]})
    with pytest.raises(ValueError, match="level 0 has no test episodes"):
        plan_precision.draw_states(one, 4, [0, 1], seed=1)
    for impl in ("torch", "warp"):
        r = plan_precision.compare_precisions(model, task, cfg, obs, ["fp32", "fp16", "bf16"], impl=impl, warm=1)
        assert (r["fp32"]["return_err"] == 0).all() and (r["fp32"]["same_first"] == 1).all()
        assert (r["fp32"]["state_err"] == 0).all()
        for p in ("fp16", "bf16"):
            x = r[p]
            assert all(v.shape == (6,) for v in x.values())
            assert (x["return_err"] > 0).all() and (x["return_err"] < 0.5).all(), (impl, p, x["return_err"])
            assert (x["rank_corr"] > 0.9).all(), (impl, p, x["rank_corr"])
            assert (x["regret"] >= 0).all() and (x["regret"][x["same_first"] == 1] == 0).all()
            assert (x["state_err"] > 0).all()
        assert r["bf16"]["return_err"].mean() > r["fp16"]["return_err"].mean()  # 8 mantissa bits against 11
    assert plan_precision.main([str(ckpt), str(data), "--states", "4", "--warm", "1"]) == 0
    out = capsys.readouterr().out
    assert "| fp16 |" in out and "| bf16 |" in out and "4 states from levels 0, 1" in out
    for bad, msg in ((["--precisions", "fp32"], "--precisions fp32 not allowed; allowed: fp16, bf16"),
                     (["--levels", "3"], "--levels [3] not in"), (["--impl", "jax"], "--impl 'jax' is not known")):
        with pytest.raises(SystemExit) as e:
            plan_precision.main([str(ckpt), str(data), *bad])
        assert e.value.code == 2 and msg in capsys.readouterr().err
