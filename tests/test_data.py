"""Datasets: collection round trip, the split, statistics, and refusal of bad files."""

import json

import numpy as np
import pytest

import torch

from warpmb import collect
from warpmb.data import (ACTION_LABEL, Dataset, Episodes, sliding_mean_actions, split_indices, step_windows,
                         subsample, window_label)
from warpmb.losses import gather_windows, sample_windows


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    assert collect.main(["--task", "walker-walk", "--source", "mpc", "--out", str(out), "--episodes", "10",
                         "--levels", "0,4", "--max-steps", "4", "--envs", "3", "--device", "cpu", "--no-progress"]) == 0
    return out


def test_collection_round_trip(dataset_dir):
    ds = Dataset.load(dataset_dir, task="walker-walk")
    assert ds.task == "walker-walk" and ds.base_dt == 0.005 and sorted(ds.levels) == [0, 4]
    ep = ds.levels[4]
    # 4 control steps of 0.01 s recorded every 0.005 s
    assert ep.obs.shape == (5, 9, 25) and ep.actions.shape == (5, 8, 6) and ep.qpos.shape == (5, 9, 9)
    np.testing.assert_array_equal(ep.actions[:, 0], ep.actions[:, 1])  # an action is held for a control step
    meta = json.loads((dataset_dir / "meta.json").read_text())
    assert meta["level_ids"] == [0, 4] and meta["levels"]["4"]["n_episodes"] == 5
    np.testing.assert_allclose(meta["levels"]["0"]["returns"], ds.levels[0].returns(), rtol=1e-5)
    assert "mujoco" in meta["levels"]["0"]["versions"]
    # the recorded state reproduces the recorded observation
    from warpmb.tasks import get_task
    task = get_task("walker-walk")
    env = task.make_env(0)
    env.reset()
    env.physics.data.qpos[:] = ep.qpos[2, 5]
    env.physics.data.qvel[:] = ep.qvel[2, 5]
    env.physics.forward()
    np.testing.assert_allclose(task.observe_physics(env)[:15], ep.obs[2, 5, :15], atol=1e-5)


def test_collect_resumes_finished_levels(dataset_dir, capsys):
    mtime = (dataset_dir / "level_0.npz").stat().st_mtime_ns
    assert collect.main(["--task", "walker-walk", "--source", "mpc", "--out", str(dataset_dir), "--episodes", "10",
                         "--levels", "0,4", "--max-steps", "4", "--envs", "3", "--device", "cpu", "--no-progress"]) == 0
    assert "already collected" in capsys.readouterr().err
    assert (dataset_dir / "level_0.npz").stat().st_mtime_ns == mtime


def test_split_is_disjoint_by_episode_and_deterministic():
    for n in (2, 5, 100):
        tr, te = split_indices(n, 3, "train"), split_indices(n, 3, "test")
        assert len(te) == max(1, round(0.2 * n)) and not set(tr) & set(te) and sorted([*tr, *te]) == list(range(n))
        np.testing.assert_array_equal(te, split_indices(n, 3, "test"))


def test_stats_and_subsample(dataset_dir):
    ds = Dataset.load(dataset_dir)
    st = ds.stats(0.01, offsets="first")
    train = subsample(ds.split("train"), ds.base_dt, 0.01)
    assert train.obs.shape[1] == 5  # 8 base steps of 0.005 s -> 4 model steps of 0.01 s
    obs = train.obs.reshape(-1, 25).astype(np.float64)
    np.testing.assert_allclose(st.obs_mean, obs.mean(0), rtol=1e-5, atol=1e-6)
    cov = st.obs_chol.astype(np.float64) @ st.obs_chol.T
    np.testing.assert_allclose(cov, np.cov(obs, rowvar=False), atol=1e-4)
    # over all offsets (the default): every base observation, every model step from every base step
    base = ds.split("train")
    every = ds.stats(0.01)
    np.testing.assert_allclose(every.obs_mean, base.obs.reshape(-1, 25).astype(np.float64).mean(0), rtol=1e-5, atol=1e-6)
    delta = ((base.obs[:, 2:] - base.obs[:, :-2]) / 0.01).reshape(-1, 25).astype(np.float64)
    np.testing.assert_allclose(every.delta_mean, delta.mean(0), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="multiple of the dataset's base step 0.005"):
        ds.stats(0.0075)


# ---------------------------------------------------------------------------- windows at every offset

def _integer_episodes(n: int, k: int) -> Episodes:
    """Observations that name their episode and base step (obs[e, s] = (1000 e + s, -(1000 e + s))) and
    small integer actions, so every window is distinct and every mean of actions is exact."""
    idx = 1000.0 * np.arange(n)[:, None] + np.arange(k + 1)[None, :]
    obs = np.stack([idx, -idx], -1).astype(np.float32)
    act = np.stack([(np.arange(n * k) * 7 % 5).reshape(n, k), (np.arange(n * k) % 4).reshape(n, k) - 1.0], -1)
    return Episodes(obs, act.astype(np.float32), np.zeros((n, k), np.float32), np.zeros((n, k + 1, 1)),
                    np.zeros((n, k + 1, 1)))


def _distinct(win, horizon: int) -> set:
    return {(win.window(e, s, horizon)[0].tobytes(), win.window(e, s, horizon)[1].tobytes())
            for e in range(win.n_episodes) for s in range(win.n_starts(horizon))}


@pytest.mark.parametrize("n,k,m,h", [(2, 13, 3, 2), (3, 20, 5, 1), (1, 12, 4, 3), (2, 9, 1, 4)])
def test_windows_start_at_every_base_step_and_are_counted_exactly(n, k, m, h):
    """N (K - H m + 1) distinct windows of H model steps with all offsets, N (floor(K / m) - H + 1) with the
    first offset only; sampling (uniform with replacement) reaches every one of them and nothing else."""
    ep = _integer_episodes(n, k)
    windows = {o: step_windows(ep, 0.01, 0.01 * m, o) for o in ("all", "first")}
    assert len(_distinct(windows["all"], h)) == windows["all"].n_episodes * windows["all"].n_starts(h) == n * (k - h * m + 1)
    assert len(_distinct(windows["first"], h)) == n * windows["first"].n_starts(h) == n * (k // m - h + 1)
    assert _distinct(windows["first"], h) <= _distinct(windows["all"], h)  # offset 0 is one of the offsets
    assert windows["all"].model_steps == windows["first"].model_steps == k // m
    for o, win in windows.items():
        g = torch.Generator().manual_seed(0)
        ep_i, start = sample_windows(win.n_episodes, win.n_rows - 1, h, 4, 2000, g, stride=win.stride)
        ow, aw = gather_windows(torch.tensor(win.obs), torch.tensor(win.actions), ep_i, start, h, win.stride)
        drawn = {(a.numpy().tobytes(), b.numpy().tobytes()) for a, b in zip(ow.reshape(-1, h + 1, 2),
                                                                          aw.reshape(-1, h, 2))}
        assert drawn == _distinct(win, h), o
    if m == 1:  # both layouts are the same arrays
        for name in ("obs", "actions"):
            np.testing.assert_array_equal(getattr(windows["all"], name), getattr(windows["first"], name))


def test_a_window_at_an_odd_offset_is_the_hand_computed_one():
    n, k, m, h = 2, 13, 3, 3
    ep = _integer_episodes(n, k)
    win = step_windows(ep, 0.005, 0.015, "all")
    assert win.stride == 3 and win.obs is ep.obs  # the observations stay at the base step, not copied
    assert win.actions.shape == (n, k - m + 1, 2)
    s = 3 + 2  # base step 5: not a multiple of m
    want_obs = ep.obs[1, [5, 8, 11]]
    o, a = win.window(1, s, 2)
    np.testing.assert_array_equal(o, want_obs)
    want_act = np.array([ep.actions[1, 5:8].astype(np.float64).mean(0), ep.actions[1, 8:11].astype(np.float64).mean(0)],
                        np.float32)
    np.testing.assert_array_equal(a, want_act)
    assert o[0, 0] == 1005 and o[2, 0] == 1011
    # the last valid start, s = K - H m = 4, ends at base step 13 = K; one further does not fit
    o, a = win.window(0, k - h * m, h)
    np.testing.assert_array_equal(o[:, 0], [4, 7, 10, 13])
    with pytest.raises(ValueError, match="outside"):
        win.window(0, k - h * m + 1, h)
    # the same window through the trainer's gather (one indexing op on the device tensors)
    ow, aw = gather_windows(torch.tensor(win.obs), torch.tensor(win.actions), torch.tensor([[1]]), torch.tensor([[s]]),
                            2, win.stride)
    np.testing.assert_array_equal(ow[0, 0].numpy(), want_obs)
    np.testing.assert_array_equal(aw[0, 0].numpy(), want_act)
    # offset 0 of 'all' is 'first': subsample's labels
    np.testing.assert_array_equal(sliding_mean_actions(ep.actions, m)[:, ::m][:, :k // m],
                                  subsample(ep, 0.005, 0.015).actions)


def test_normalisation_statistics_cover_every_offset():
    n, k, m = 2, 13, 3
    ep = _integer_episodes(n, k)
    st = step_windows(ep, 0.005, 0.015, "all").stats(0.015)
    obs = ep.obs.reshape(-1, 2).astype(np.float64)  # every base observation once
    act = np.array([ep.actions[e, s:s + m].astype(np.float64).mean(0) for e in range(n) for s in range(k - m + 1)])
    delta = np.array([(ep.obs[e, s + m] - ep.obs[e, s]) / 0.015 for e in range(n) for s in range(k - m + 1)], np.float64)
    np.testing.assert_allclose(st.obs_mean, obs.mean(0), rtol=1e-6)
    np.testing.assert_allclose(st.obs_std, obs.std(0), rtol=1e-6)
    np.testing.assert_allclose(st.act_mean, act.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(st.act_std, act.std(0), rtol=1e-6)
    np.testing.assert_allclose(st.delta_mean, delta.mean(0), rtol=1e-5)
    np.testing.assert_allclose(st.delta_std, np.maximum(delta.std(0), 1e-6), rtol=1e-5, atol=1e-6)
    first = step_windows(ep, 0.005, 0.015, "first").stats(0.015)
    sub = subsample(ep, 0.005, 0.015)
    np.testing.assert_allclose(first.obs_mean, sub.obs.reshape(-1, 2).astype(np.float64).mean(0), rtol=1e-6)
    assert not np.allclose(first.obs_mean, st.obs_mean)


def test_window_label_changes_only_where_the_windows_change():
    assert window_label("first", 5) == window_label("all", 1) == window_label("first", 1) == ACTION_LABEL
    assert window_label("all", 5) != ACTION_LABEL and window_label("all", 2) == window_label("all", 5)
    with pytest.raises(ValueError, match="offsets='some' must be one of all, first"):
        step_windows(_integer_episodes(1, 4), 0.01, 0.02, "some")


def test_subsample_labels_a_model_step_with_the_mean_of_its_actions():
    rng = np.random.default_rng(0)
    n, k, m = 3, 12, 4
    ep = Episodes(rng.normal(size=(n, k + 1, 5)).astype(np.float32), rng.normal(size=(n, k, 2)).astype(np.float32),
                  rng.random((n, k)).astype(np.float32), rng.normal(size=(n, k + 1, 2)), rng.normal(size=(n, k + 1, 2)))
    sub = subsample(ep, 0.01, 0.04)
    np.testing.assert_allclose(sub.actions, ep.actions.reshape(n, 3, m, 2).mean(2), rtol=1e-6)
    np.testing.assert_array_equal(sub.obs, ep.obs[:, ::m])
    np.testing.assert_array_equal(sub.rewards, ep.rewards[:, m - 1::m])  # the reward at the end of each step


def test_mean_action_label_explains_the_simulated_velocity_change(tmp_path):
    """Against C MuJoCo: ball_in_cup at the paper's 0.04 s model step spans 4 random 0.01 s actions; the
    cup's velocity change over the step is far better explained (linear least squares on obs and action)
    by the mean action than by the first (on this data, 2026-12-15: R^2 0.87 against 0.56)."""
    assert collect.main(["--task", "ball_in_cup-catch", "--source", "mpc", "--out", str(tmp_path), "--episodes", "4",
                         "--levels", "0", "--max-steps", "200", "--envs", "4", "--device", "cpu", "--no-progress"]) == 0
    ds = Dataset.load(tmp_path)
    ep = ds.levels[0]
    sub = subsample(ep, ds.base_dt, 0.04)
    d = np.diff(sub.obs, axis=1)[..., 4:6].reshape(-1, 2)  # cup x/z velocity change over a model step
    x0 = sub.obs[:, :-1].reshape(-1, sub.obs.shape[-1])

    def r2(act):
        x = np.c_[x0, act.reshape(-1, act.shape[-1]), np.ones(len(x0))]
        coef, *_ = np.linalg.lstsq(x, d, rcond=None)
        return float(np.mean(1 - ((d - x @ coef) ** 2).sum(0) / ((d - d.mean(0)) ** 2).sum(0)))

    first = ep.actions[:, :sub.n_steps * 4:4]
    r_mean, r_first = r2(sub.actions), r2(first)
    assert r_mean > r_first + 0.15 and r_mean > 0.7, (r_mean, r_first)


def test_corrupt_truncated_and_foreign_files_are_refused(dataset_dir, tmp_path):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(dataset_dir, bad)
    with pytest.raises(ValueError, match="holds task 'walker-walk', not 'cartpole-swingup'"):
        Dataset.load(bad, task="cartpole-swingup")
    data = (bad / "level_4.npz").read_bytes()
    (bad / "level_4.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="level_4.npz is corrupt or truncated"):
        Dataset.load(bad)
    (bad / "level_4.npz").unlink()
    with pytest.raises(ValueError, match="missing"):
        Dataset.load(bad)
    (bad / "meta.json").write_text("{not json")
    with pytest.raises(ValueError, match="meta.json is corrupt"):
        Dataset.load(bad)


def test_episodes_concat_and_select():
    e = Episodes(np.zeros((2, 3, 4)), np.zeros((2, 2, 1)), np.ones((2, 2)), np.zeros((2, 3, 2)), np.zeros((2, 3, 2)))
    both = Episodes.concat([e, e.select([1])])
    assert both.n_episodes == 3 and both.n_steps == 2
    np.testing.assert_allclose(both.returns(), 1000.0)


@pytest.mark.parametrize("argv,message", [
    (["--levels", "0,7"], "each of [0, 1, 2, 3, 4] at most once"),
    (["--episodes", "7"], "--episodes 7 must be a positive multiple of the 5 levels"),
    (["--task", "pendulum"], "unknown task 'pendulum'"),
    (["--random-actions", "pink"], "--random-actions 'pink' is not known; allowed: uniform, smooth"),
    (["--random-actions", "smooth", "--levels", "1,2"], "acts on the random level 0, which --levels 1,2 leaves out"),
])
def test_collect_usage_errors(tmp_path, capsys, argv, message):
    base = {"--task": "cartpole-swingup", "--source": "mpc", "--out": str(tmp_path), "--device": "cpu"}
    for k, v in zip(argv[::2], argv[1::2]):
        base[k] = v
    with pytest.raises(SystemExit) as e:
        collect.main([x for kv in base.items() for x in kv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_smooth_random_level_samples_as_the_planner_does(tmp_path):
    """--random-actions smooth: level 0 acts with the planner's samples around a zero mean (smooth, in
    bounds, reproducible), its settings hash differs from the uniform level's, and the uniform level's
    settings (and so every dataset collected before the option) are unchanged."""
    import dataclasses

    from warpmb import storage
    from warpmb.tasks import get_task
    task = get_task("walker-walk")
    a = collect.smooth_random_actions(task, 2, 120, seed=5)
    assert a.shape == (2, 120, 6) and np.abs(a).max() <= 1.0
    np.testing.assert_array_equal(a, collect.smooth_random_actions(task, 2, 120, seed=5))
    assert not np.array_equal(a[0], a[1])
    # the planner's colored noise (beta 2 over control points every 0.05 s, linearly interpolated) moves
    # an action by ~0.1 per 0.01 s step; i.i.d. uniform actions move by 2/3 on average
    assert np.abs(np.diff(a, axis=1)).mean() < 0.2
    cup = collect.smooth_random_actions(get_task("ball_in_cup-catch"), 1, 40, seed=5)  # plan_dt 0.04 s, 4 controls
    np.testing.assert_array_equal(cup[:, 0::4], cup[:, 3::4])  # each planned step's action held over its controls
    assert not np.array_equal(cup[:, 0::4], cup[:, 4::4][:, :1].repeat(10, 1))
    out = {}
    for kind in ("uniform", "smooth"):
        out[kind] = tmp_path / kind
        assert collect.main(["--task", "walker-walk", "--source", "mpc", "--out", str(out[kind]), "--episodes", "2",
                             "--levels", "0", "--max-steps", "60", "--envs", "2", "--device", "cpu",
                             "--random-actions", kind,
                             "--no-progress"]) == 0
    metas = {k: json.loads((v / "meta.json").read_text())["levels"]["0"] for k, v in out.items()}
    assert metas["smooth"]["random_actions"] == "smooth" and "random_actions" not in metas["uniform"]
    old = dict(task="walker-walk", level=0, rule=dataclasses.asdict(collect.LEVELS[0]), seed=0, max_steps=60,
               n_episodes=2, base_dt=0.005, backend=None)
    assert metas["uniform"]["settings_hash"] == storage.settings_hash(old) != metas["smooth"]["settings_hash"]
    # walker's small-scale level 0 as collected since 2026-12-13 (the results' datasets) keeps its hash
    assert storage.settings_hash(dict(old, max_steps=500, n_episodes=20)) == "5920a521d2f45499"
    acts = {k: Dataset.load(v).levels[0].actions[:, ::2] for k, v in out.items()}  # (2, 60, 6) per control step
    np.testing.assert_allclose(acts["smooth"], collect.smooth_random_actions(task, 2, 60, seed=0), atol=1e-6)
    assert np.abs(np.diff(acts["uniform"], axis=1)).mean() > 0.5 > 0.2 > np.abs(np.diff(acts["smooth"], axis=1)).mean()


def test_colored_action_noise_levels(tmp_path, capsys):
    """--action-noise colored: the noisy MPC levels add colored noise of the planner's beta (unit variance,
    correlated within a planning horizon, independent across horizons, environments and action dims);
    the white-noise levels and the noise-free level 4 keep the settings hashes they always had."""
    from warpmb.tasks import get_task
    task = get_task("walker-walk")  # horizon 0.5 s / control 0.01 s: windows of 50 steps
    z = collect.colored_action_noise(task, 256, 120, seed=3)
    assert z.shape == (256, 120, 6)
    np.testing.assert_array_equal(z, collect.colored_action_noise(task, 256, 120, seed=3))
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1.0) < 0.05
    lag1 = lambda x: float((x[:, :-1] * x[:, 1:]).mean() / (x * x).mean())  # noqa: E731
    assert lag1(z[:, :50]) > 0.8  # beta 2: neighbouring steps move together (white noise: ~0)
    assert abs(float((z[:, 49] * z[:, 50]).mean())) < 0.15  # the next horizon is a fresh sample
    assert abs(float((z[..., 0] * z[..., 1]).mean())) < 0.1
    out = {}
    for kind in ("gaussian", "colored"):
        out[kind] = tmp_path / kind
        assert collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(out[kind]),
                             "--episodes", "2", "--levels", "1,4", "--max-steps", "6", "--envs", "1", "--device", "cpu",
                             "--action-noise", kind, "--no-progress"]) == 0
    metas = {k: json.loads((v / "meta.json").read_text())["levels"] for k, v in out.items()}
    assert metas["colored"]["1"]["action_noise"] == "colored" and "action_noise" not in metas["gaussian"]["1"]
    assert metas["colored"]["1"]["settings_hash"] != metas["gaussian"]["1"]["settings_hash"]
    assert metas["colored"]["4"]["settings_hash"] == metas["gaussian"]["4"]["settings_hash"]
    acts = {k: Dataset.load(v).levels[1].actions for k, v in out.items()}
    assert not np.allclose(acts["colored"], acts["gaussian"])
    with pytest.raises(SystemExit):
        collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(tmp_path / "x"), "--levels", "0,4",
                      "--episodes", "2", "--device", "cpu", "--action-noise", "colored"])
    assert "acts on the noisy levels 1-3, which --levels 0,4 leaves out" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        collect.main(["--task", "cartpole-swingup", "--source", "mpc", "--out", str(tmp_path / "x"), "--device", "cpu",
                      "--action-noise", "pink"])
    assert "--action-noise 'pink' is not known; allowed: gaussian, colored" in capsys.readouterr().err
