"""The learning agent as a data source (warpmb.learner through ``python -m warpmb.collect --source learner``),
the coverage statistics of a level (warpmb.coverage) and evaluate's ``--true-prefix``."""

import json

import numpy as np
import pytest
import torch

from warpmb import collect, coverage, evaluate, learner
from warpmb.data import Dataset, Episodes
from warpmb.tasks import get_task
from warpmb.train import TrainingDiverged

SMOKE = ["--task", "cartpole-swingup", "--source", "learner", "--episodes", "4", "--levels", "0,1", "--max-steps", "30",
         "--learner-updates", "10", "--learner-particles", "8", "--learner-net", "2x16", "--device", "cpu",
         "--no-progress"]


def _levels(path):
    ds = Dataset.load(path)
    return {lv: ep for lv, ep in ds.levels.items()}, ds.meta


def test_learner_collects_rounds_resumes_after_a_kill_and_records_its_models(tmp_path, capsys, monkeypatch):
    a = tmp_path / "a"
    assert collect.main([*SMOKE, "--out", str(a)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["source"] == "learner" and sorted(summary["levels"]) == ["0", "1"]
    levels, meta = _levels(a)
    assert meta["source"] == "learner" and meta["learner"]["updates"] == 10 and meta["learner"]["particles"] == 8
    r1 = meta["levels"]["1"]
    model = a / r1["model"]
    assert model.is_file() and r1["model"].startswith("learner/round_1-")
    assert r1["model_settings_hash"] and r1["previous"] == [meta["levels"]["0"]["settings_hash"]]
    assert meta["levels"]["0"]["random_actions"] == "smooth"  # round 0: the planner's own random samples
    assert levels[0].n_episodes == 2 and levels[1].n_steps == 30  # cartpole records every control step
    for lv in (0, 1):
        assert meta["levels"][str(lv)]["coverage"]["return_mean"] == pytest.approx(levels[lv].returns().mean(),
                                                                                   rel=1e-5)
    # the round's model trained on round 0 alone
    ck = torch.load(model, weights_only=True)
    assert ck["dataset"]["levels"] == [0] and ck["updates_done"] == 10

    # killed between the rounds: round 1 never started; the rerun collects it as the uninterrupted run did
    b = tmp_path / "b"
    real = learner.collect_round

    def killed(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(learner, "collect_round", killed)
    with pytest.raises(KeyboardInterrupt):
        collect.main([*SMOKE, "--out", str(b)])
    assert (b / "level_0.npz").is_file() and not (b / "level_1.npz").exists()
    assert json.loads((b / "meta.json").read_text())["levels"].keys() == {"0"}
    monkeypatch.setattr(learner, "collect_round", real)
    mtime = (b / "level_0.npz").stat().st_mtime_ns
    capsys.readouterr()
    assert collect.main([*SMOKE, "--out", str(b)]) == 0
    assert "level 0 already collected" in capsys.readouterr().err
    assert (b / "level_0.npz").stat().st_mtime_ns == mtime
    levels_b, meta_b = _levels(b)
    for lv in (0, 1):
        np.testing.assert_array_equal(levels_b[lv].obs, levels[lv].obs)
        np.testing.assert_array_equal(levels_b[lv].actions, levels[lv].actions)
    assert meta_b["levels"]["1"]["settings_hash"] == r1["settings_hash"]

    # a finished run is not redone; other learner settings collect round 1 again (round 0 is shared)
    capsys.readouterr()
    assert collect.main([*SMOKE, "--out", str(b)]) == 0
    err = capsys.readouterr().err
    assert "level 1 already collected" in err and "training" not in err
    other = [x if x != "8" else "12" for x in SMOKE]
    assert collect.main([*other, "--out", str(b)]) == 0
    _, meta_c = _levels(b)
    assert meta_c["levels"]["1"]["settings_hash"] != r1["settings_hash"]
    assert meta_c["levels"]["0"]["settings_hash"] == meta["levels"]["0"]["settings_hash"]
    assert [p.name for p in (b / "learner").iterdir()] == [meta_c["levels"]["1"]["model"].split("/")[1]]


def test_learner_precision_is_how_the_rounds_plan_not_what_the_data_are(tmp_path, capsys, monkeypatch):
    """--learner-precision: each round's planner gets that matmul precision (torch's TF32 flag on during
    the round only), the level's metadata records it, and the settings hashes are the fp32 run's
    (an execution option, like --learner-backend)."""
    import warpmb.backends as backends_mod
    seen = []
    real_make, real_collect = backends_mod.make_learned_dynamics, collect.collect_level

    def make(*args, precision="fp32", **kwargs):
        seen.append(("dynamics", precision))
        return real_make(*args, precision=precision, **kwargs)

    def collect_level(*args, **kwargs):
        seen.append(("tf32 flag", torch.backends.cuda.matmul.allow_tf32))
        return real_collect(*args, **kwargs)
    monkeypatch.setattr(learner, "make_learned_dynamics", make)
    monkeypatch.setattr(collect, "collect_level", collect_level)
    flag = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = True  # the fp32 round must turn it off
    try:
        assert collect.main([*SMOKE, "--out", str(tmp_path / "f"), "--learner-backend", "torch"]) == 0
        assert torch.backends.cuda.matmul.allow_tf32  # and give it back
    finally:
        torch.backends.cuda.matmul.allow_tf32 = flag
    assert collect.main([*SMOKE, "--out", str(tmp_path / "t"), "--learner-backend", "torch",
                         "--learner-precision", "tf32"]) == 0
    capsys.readouterr()
    assert seen == [("tf32 flag", True), ("dynamics", "fp32"), ("tf32 flag", False),
                    ("tf32 flag", flag), ("dynamics", "tf32"), ("tf32 flag", True)]
    assert torch.backends.cuda.matmul.allow_tf32 == flag  # restored after the round
    (_, fp32), (_, tf32) = _levels(tmp_path / "f"), _levels(tmp_path / "t")
    assert fp32["levels"]["1"]["planner_precision"] == "fp32" and tf32["levels"]["1"]["planner_precision"] == "tf32"
    assert tf32["levels"]["1"]["settings_hash"] == fp32["levels"]["1"]["settings_hash"]
    assert "precision" not in tf32["learner"]


def test_a_diverging_round_exits_1_and_keeps_the_rounds_before_it(tmp_path, capsys, monkeypatch):
    import warpmb.train as train_mod

    def diverge(*args, **kwargs):
        raise TrainingDiverged("training stopped: non-finite loss at update 3")
    monkeypatch.setattr(train_mod, "train", diverge)
    out = tmp_path / "d"
    assert collect.main([*SMOKE, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "diverged" in err and "non-finite loss at update 3" in err and str(out) in err
    assert (out / "level_0.npz").is_file() and not (out / "level_1.npz").exists()
    assert json.loads((out / "meta.json").read_text())["level_ids"] == [0]


def test_collect_collects_from_the_learner_by_default(tmp_path):
    """No --source: the learner's rounds (round 0 alone here: smooth random actions, nothing trained)."""
    out = tmp_path / "d"
    assert collect.main(["--task", "cartpole-swingup", "--out", str(out), "--episodes", "1", "--levels", "0",
                         "--max-steps", "5", "--device", "cpu", "--no-progress"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["source"] == "learner"


@pytest.mark.parametrize("argv,message", [
    (["--source", "mpo"], "--source 'mpo' is not known; allowed: mpc, learner, mpc-starts"),
    (["--source", "learner", "--levels", "0,2"], "--levels must be 0,1,...,n-1, not 0,2"),
    (["--levels", "0,4"], "not 0,4 (--source mpc collects any levels)"),  # the default source is the learner
    (["--source", "learner", "--learner-particles", "1"], "--learner-particles 1 is not allowed"),
    (["--source", "learner", "--learner-noise", "-0.1"], "--learner-noise -0.1 is not allowed"),
    (["--source", "learner", "--learner-model", "gp"], "--learner-model 'gp' is not known; allowed: det, stoch"),
    (["--source", "learner", "--learner-backend", "jax"], "--learner-backend 'jax' is not known"),
    (["--source", "learner", "--learner-precision", "fp8"], "--learner-precision 'fp8' is not known; allowed: fp32"),
    (["--source", "mpc", "--learner-precision", "tf32"],
     "--learner-precision apply to --source learner, not --source mpc"),
    (["--source", "learner", "--learner-net", "2x"], "give LAYERSxUNITS"),
    (["--source", "mpc", "--learner-updates", "5"], "--learner-updates apply to --source learner, not --source mpc"),
    (["--max-steps", "5000"], "--max-steps 5000 is longer than cartpole-swingup's episode of 1000"),
    (["--random-actions", "smooth"], "--random-actions apply to --source mpc or mpc-starts, not --source learner"),
    (["--action-noise", "colored"], "--action-noise apply to --source mpc or mpc-starts, not --source learner"),
    (["--source", "mpc-starts", "--max-steps", "3"], "--max-steps 3 must be >= 4"),
])
def test_collect_refuses_bad_sources_with_exit_code_2(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        collect.main(["--task", "cartpole-swingup", "--out", str(tmp_path / "x"), "--device", "cpu", *argv])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_mpc_starts_spends_the_budget_on_more_shorter_episodes(tmp_path, capsys):
    out = tmp_path / "s"
    assert collect.main(["--task", "cartpole-swingup", "--out", str(out), "--source", "mpc-starts", "--episodes", "1",
                         "--levels", "0", "--max-steps", "40", "--device", "cpu", "--no-progress"]) == 0
    levels, meta = _levels(out)
    assert levels[0].n_episodes == 4 and levels[0].n_steps == 10 and meta["source"] == "mpc-starts"


# ----------------------------------------------------------------------------------------- coverage


def _walker_episode(heights: list[float]) -> tuple[np.ndarray, np.ndarray]:
    task = get_task("walker-walk")
    obs = np.zeros((1, len(heights), task.obs_dim), np.float32)
    obs[0, :, task.obs_slice("height")] = np.array(heights, np.float32)[:, None]
    return obs, np.zeros((1, len(heights), task.model.nq))


def test_walker_coverage_counts_lying_steps_get_ups_and_falls():
    task = get_task("walker-walk")
    dt = 0.1  # HOLD_S = 0.5 s: a stand counts after 5 records above 1.1 m
    # start lying (4 steps), get up and stand 6 steps, fall (3 steps lying), stand 3 (too short), lie 2
    h = [1.3] + [0.3] * 4 + [1.2] * 6 + [0.5] * 3 + [1.2] * 3 + [0.6] * 2
    obs, qpos = _walker_episode(h)
    rewards = np.array([[0.5] * (len(h) - 1)], np.float32)
    cov = coverage.level_coverage(task, obs, qpos, rewards, dt)
    after = np.array(h[1:])  # the states after each step
    assert cov["lying_share"] == pytest.approx(float((after < 0.8).mean()))
    assert cov["getups"] == 1 and cov["falls"] == 1
    assert cov["return_min"] == cov["return_mean"] == cov["return_max"] == pytest.approx(500.0)
    ev = coverage.transitions(after, dt)
    assert [(e.kind, e.step) for e in ev] == [("getup", 4), ("fall", 10)]


def test_an_episode_that_starts_standing_falls_without_a_get_up():
    ev = coverage.transitions(np.array([1.25] * 6 + [0.4] * 3), 0.1)
    assert [(e.kind, e.step) for e in ev] == [("fall", 6)]


def test_finger_coverage_is_the_share_of_steps_touching_the_spinner():
    task = get_task("finger-spin")
    obs = np.zeros((2, 5, task.obs_dim), np.float32)
    obs[0, 1:3, task.obs_slice("touch")] = [0.2, 0.0]  # two of the four steps after the start touch
    obs[1, 4, task.obs_slice("touch")] = [0.0, 0.1]  # one of four
    cov = coverage.level_coverage(task, obs, np.zeros((2, 5, task.model.nq)), np.ones((2, 4), np.float32), 0.01)
    assert cov["contact_share"] == pytest.approx(3 / 8)
    assert cov["return_mean"] == pytest.approx(1000.0)
    assert "lying_share" not in cov


def test_flat_levels_are_pairs_within_five_percent():
    assert coverage.flat_levels({0: 34.0, 1: 710.0, 2: 884.0, 3: 905.0, 4: 938.0}) == [(2, 3), (3, 4)]
    assert coverage.flat_levels({0: 0.0, 1: 0.0}) == []  # no returns to compare


def test_collect_flags_levels_that_do_not_spread(tmp_path, capsys, monkeypatch):
    def same(task, rule, level, indices, *a, **k):
        n, k_ = len(indices), 6
        ep = Episodes(np.zeros((n, k_ + 1, task.obs_dim), np.float32), np.zeros((n, k_, task.act_dim), np.float32),
                      np.full((n, k_), 0.5, np.float32), np.zeros((n, k_ + 1, task.model.nq)),
                      np.zeros((n, k_ + 1, task.model.nv)))
        return ep, np.zeros(n)
    monkeypatch.setattr(collect, "collect_batch", same)
    out = tmp_path / "flat"
    assert collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(out), "--episodes", "2",
                         "--levels", "0,1", "--max-steps", "6", "--device", "cpu", "--backend", "mujoco-c",
                         "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["flat_levels"] == [[0, 1]]
    assert "levels 0 and 1 do not spread" in cap.err


# ----------------------------------------------------------------------------------------- --true-prefix


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from warpmb.config import paper_train_config
    from warpmb.train import train
    d = tmp_path_factory.mktemp("tp")
    assert collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(d / "data"), "--episodes", "2",
                         "--levels", "0", "--max-steps", "30", "--device", "cpu", "--no-progress"]) == 0
    cfg = paper_train_config("cartpole-swingup", "det", hidden_layers=2, hidden_units=16, updates=5, horizon=2)
    train(cfg, Dataset.load(d / "data"), d / "m.pt", progress=False)
    return d / "m.pt"


def test_true_prefix_plans_the_first_steps_with_the_true_model(tmp_path, tiny_checkpoint, capsys):
    common = ["--task", "cartpole-swingup", "--episodes", "1", "--max-steps", "8", "--device", "cpu", "--seed", "2",
              "--particles", "8", "--horizon", "0.1", "--no-progress"]
    assert evaluate.main([*common, "--model", "true", "--backend", "mujoco-c", "--out", str(tmp_path / "true")]) == 0
    assert evaluate.main([*common, "--model", str(tiny_checkpoint), "--true-prefix", "5", "--true-backend",
                          "mujoco-c", "--out", str(tmp_path / "tp")]) == 0
    assert evaluate.main([*common, "--model", str(tiny_checkpoint), "--out", str(tmp_path / "learned")]) == 0
    s = json.loads((tmp_path / "tp" / "summary.json").read_text())
    assert s["true_prefix"] == 5 and s["true_backend"] == "mujoco-c"
    acts = {k: np.load(tmp_path / k / "episode_0.npz")["actions"] for k in ("true", "tp", "learned")}
    np.testing.assert_array_equal(acts["tp"][:5], acts["true"][:5])  # the same planner, seed and start state
    assert not np.array_equal(acts["tp"][5:], acts["true"][5:])
    assert not np.array_equal(acts["tp"][:5], acts["learned"][:5])
    # the discrepancy counts the learned model's plans only: 3 of the 8 steps (one plan per step)
    assert np.load(tmp_path / "tp" / "episode_0.npz")["reward_discrepancy"].shape == (3,)
    # the prefix is part of the settings: the folders are told apart
    assert s["settings_hash"] != json.loads((tmp_path / "learned" / "summary.json").read_text())["settings_hash"]


@pytest.mark.parametrize("argv,message", [
    (["--true-prefix", "-1"], "--true-prefix -1 must be in [0, 8]"),
    (["--true-prefix", "9"], "--true-prefix 9 must be in [0, 8]"),
    (["--true-prefix", "3", "--true-backend", "physx"], "--true-backend 'physx' is not known"),
])
def test_true_prefix_refuses_bad_values(tmp_path, tiny_checkpoint, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "cartpole-swingup", "--model", str(tiny_checkpoint), "--max-steps", "8",
                       "--device", "cpu", "--out", str(tmp_path / "x"), *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_true_prefix_needs_a_learned_model(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "cartpole-swingup", "--model", "true", "--true-prefix", "3", "--device", "cpu",
                       "--out", str(tmp_path / "x")])
    assert e.value.code == 2 and "--true-prefix 3 hands over to a learned model" in capsys.readouterr().err


def test_summary_lists_a_walker_episodes_falls_and_get_ups():
    task = get_task("walker-walk")
    h = np.array([1.3] * 2 + [0.3] * 60 + [1.25] * 60, np.float32)  # control_dt 0.01: a stand after 50 steps up
    ep = evaluate.Episode(0, np.zeros(task.model.nq), np.zeros(task.model.nv), np.zeros((len(h), task.act_dim)),
                          np.zeros((len(h) + 1, task.obs_dim)), np.zeros(len(h)), np.zeros(len(h)), task.control_dt,
                          np.zeros(0), torso_height=h)
    assert evaluate._falls_and_getups(task, ep) == dict(fall_steps=[], getup_steps=[62])
    assert evaluate._falls_and_getups(get_task("cartpole-swingup"), evaluate.Episode(
        0, np.zeros(2), np.zeros(2), np.zeros((3, 1)), np.zeros((4, 5)), np.zeros(3), np.zeros(3), 0.01,
        np.zeros(0))) == {}
