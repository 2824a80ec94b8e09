"""kernels/rollout.py and backends/learned_warp.py against a plain torch loop on Warp's CPU device.

The reference (written here, independent of backends/learned.py) steps every member with
EnsembleMLP.step and scores task.reward on the predicted observations, a step whose prediction has a
non-finite entry scoring NaN (the kernels' divergence rule); returns sum the steps and average the
members (fixed mode) or take the sequence's member (random mode, the members the kernel drew).
The Gaussian head is compared with identical noise: given (xi) or drawn in the kernel, the reference
then using draw_noise()'s materialization of exactly the kernel's draws.

Tolerances (fp32), scale = max(1, max |reference|):
- observations: 5e-6 * scale. One step agrees to ~1e-7..1e-6 * scale (dot products of <= 512 terms
  summed in different orders, see tests/test_kernel_ensemble_mlp.py); over T <= 6 steps the errors
  add (measured here: <= 2e-7 * scale on every case below).
- step rewards 5e-6, returns 2e-5 (sums of <= 6 steps): rewards are smooth in the observation with
  slopes of a few units (margins >= 0.5 on the scale of the observations), so they inherit the
  observation error (measured here: <= 2e-7 and <= 1e-6).
Wrong members, a missing step, a wrong head or reward move these far more; every comparison also
asserts that members and sequences differ by > 100 tolerances, so a mix-up cannot pass.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import warp as wp

from warpmb.backends.learned_warp import WarpEnsembleDynamics
from warpmb.backends.protocol import Dynamics
from warpmb.ensemble import EnsembleMLP
from warpmb.episodes import step_physics
from warpmb.kernels import ensemble_mlp, rewards, rollout  # conftest.py sets the kernel cache and initialises Warp
from warpmb.tasks import get_task

from .helpers import advanced_env, random_actions, start_of

OBS_TOL = 5e-6
REWARD_TOL = 5e-6
RETURN_TOL = 2e-5
B, P, T = 2, 3, 6

# (task, hidden layers, hidden units, activation, head, model dt [s]): the paper's cartpole and
# walker deterministic networks and its walker stochastic network.
CASES = {
    "cartpole-2x128-det": ("cartpole-swingup", 2, 128, "swish", "deterministic", 0.01),
    "walker-3x256-det": ("walker-walk", 3, 256, "swish", "deterministic", 0.01),
    "walker-3x512-gauss": ("walker-walk", 3, 512, "elu", "gaussian", 0.025),
    "cartpole-4x64-det": ("cartpole-swingup", 4, 64, "swish", "deterministic", 0.01),
}


@functools.cache
def _task_data(name: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(start obs (B, D) of two advanced environments, obs mean (D,), obs std (D,) along a trajectory)."""
    task = get_task(name)
    start = start_of(task, [advanced_env(task, seed=s) for s in (1, 2)]).obs
    if name == "cartpole-swingup":  # poles near and half way to upright (not hanging: rewards ~0)
        angle = torch.tensor([0.3, 2.0])
        start[:, 1], start[:, 2] = torch.cos(angle), torch.sin(angle)
    if name.startswith("walker-"):  # just below the walking speed, where the reward is steepest
        start[:, 24] = torch.tensor([0.7, 0.9])
    env = task.make_env(0)
    env.reset()
    rng = np.random.default_rng(0)
    lo, hi = task.action_bounds
    n, dm_sub = task.substeps(task.control_dt), round(env.control_timestep() / task.physics_dt)
    obs = []
    for _ in range(40):
        step_physics(env, rng.uniform(lo, hi), n, dm_sub, 0, task)
        obs.append(task.observe_physics(env))
    obs = torch.tensor(np.stack(obs), dtype=torch.float32)
    return start, obs.mean(0), obs.std(0) + 0.05


def _model(case: str, ensemble_size: int = 5, seed: int = 0, std_param: str = "std",
           s_max: float = 0.8) -> tuple[EnsembleMLP, object]:
    name, layers, units, activation, head, dt = CASES[case]
    task = get_task(name)
    _, mean, std = _task_data(name)
    torch.manual_seed(seed)
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=ensemble_size, hidden_layers=layers,
                        hidden_units=units, activation=activation, head=head, dt=dt, s_min=0.01, s_max=s_max,
                        std_param=std_param)
    # Inputs normalized by the data; each step moves the state by ~dt * 5 data std per second.
    model.set_normalization(torch.cat([mean, torch.zeros(task.act_dim)]), torch.cat([std, torch.ones(task.act_dim)]),
                            torch.zeros(task.obs_dim), 5.0 * std)
    return model, task


def _actions(task, t: int = T, seed: int = 0) -> torch.Tensor:
    return random_actions(task, (B, P, t), seed=seed).contiguous()


@torch.no_grad()
def _reference(model, task, start, actions, xi=None, members=None, low_weights=None) -> dict[str, torch.Tensor]:
    """Plain torch loop. xi: (E, N, T, D) or None; members: (B, P) (random mode) or None (fixed);
    low_weights: mixed precision (EnsembleMLP.forward), None: fp32."""
    e = model.ensemble_size
    b, p, t, a = actions.shape
    n = b * p
    x = start.repeat_interleave(p, 0)[None].expand(e, n, -1).clone()
    u_all = actions.reshape(n, t, a)
    rew, traj = [], []
    for k in range(t):
        u = u_all[:, k][None].expand(e, n, a)
        x = model.step(x, u, xi[:, :, k] if xi is not None else None, low_weights=low_weights)
        r = task.reward(x, u)
        rew.append(torch.where(torch.isfinite(x).all(-1), r, torch.full_like(r, float("nan"))))
        traj.append(x)
    member_rewards = torch.stack(rew, -1)  # (E, N, T)
    obs = torch.stack(traj, 2)  # (E, N, T, D)
    if members is None:
        return {
            "returns": member_rewards.sum(-1).mean(0).reshape(b, p),
            "member_returns": member_rewards.sum(-1).reshape(e, b, p),
            "rewards": member_rewards.mean(0).reshape(b, p, t),
            "obs": obs,
        }
    m = members.reshape(n).long()
    idx = torch.arange(n)
    picked = member_rewards[m, idx]  # (N, T)
    return {
        "returns": picked.sum(-1).reshape(b, p),
        "member_returns": picked.sum(-1).reshape(1, b, p),
        "rewards": picked.reshape(b, p, t),
        "obs": obs[m, idx][None],
    }


def _run(model, task, start, actions, mode="fixed", path="tiled", xi=None, seed=None,
         tiling=rollout.TileConfig(), device="cpu") -> tuple[dict[str, torch.Tensor], rollout.RolloutWorkspace]:
    """The kernel's outputs (on the CPU), in buffers pre-filled with a sentinel so that unwritten entries
    show; ``device`` "cuda" runs it there (tests/test_gpu.py)."""
    params = ensemble_mlp.params_from_torch(model.to(device))
    b, p, t, _ = actions.shape
    planes = model.ensemble_size if mode == "fixed" else 1
    ws = rollout.allocate_rollout_workspace(params, b, p, t, mode, path, tiling)
    full = lambda shape: torch.full(shape, -7.0, device=device)  # noqa: E731
    out = {
        "returns": full((b, p)),
        "member_returns": full((planes, b, p)),
        "rewards": full((b, p, t)),
        "obs": full((planes, b * p, t, task.obs_dim)),
    }
    members = torch.full((b, p), -1, dtype=torch.int32, device=device)
    dev = lambda x: wp.from_torch(x.to(device).contiguous())  # noqa: E731
    rollout.ensemble_rollout(
        params, task.name, dev(start), dev(actions), wp.from_torch(out["returns"]), ws,
        member_returns_out=wp.from_torch(out["member_returns"]), rewards_out=wp.from_torch(out["rewards"]),
        obs_out=wp.from_torch(out["obs"]), seed=seed, xi=dev(xi) if xi is not None else None,
        members_out=wp.from_torch(members) if mode == "random" else None,
    )
    if mode == "random":
        out["members"] = members
    return {k: v.cpu() for k, v in out.items()}, ws


def _scale(x: torch.Tensor) -> float:
    return max(1.0, float(x[torch.isfinite(x)].abs().max()))


def _assert_matches(got, ref) -> None:
    torch.testing.assert_close(got["obs"], ref["obs"], rtol=0.0, atol=OBS_TOL * _scale(ref["obs"]), equal_nan=True)
    torch.testing.assert_close(got["rewards"], ref["rewards"], rtol=0.0, atol=REWARD_TOL, equal_nan=True)
    torch.testing.assert_close(got["returns"], ref["returns"], rtol=0.0, atol=RETURN_TOL, equal_nan=True)
    torch.testing.assert_close(got["member_returns"], ref["member_returns"], rtol=0.0, atol=RETURN_TOL,
                               equal_nan=True)


def _assert_discriminating(full) -> None:
    """Sequences and members (fixed-mode reference) differ by far more than the tolerance."""
    returns = full["member_returns"]
    assert float(returns.max() - returns.min()) > 100 * RETURN_TOL
    if returns.shape[0] > 1:
        assert float((returns[0] - returns[1]).abs().max()) > 100 * RETURN_TOL


@pytest.mark.parametrize("path", ["tiled", "fallback"])
@pytest.mark.parametrize("ensemble_size", [5, 1])
@pytest.mark.parametrize("mode", rollout.MEMBER_MODES)
@pytest.mark.parametrize("case", CASES)
def test_rollout_matches_torch_loop(case, mode, ensemble_size, path):
    model, task = _model(case, ensemble_size)
    start = _task_data(task.name)[0]
    actions = _actions(task)
    xi = None
    if model.gaussian:  # identical noise on both sides
        xi = torch.randn(ensemble_size, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    got, ws = _run(model, task, start, actions, mode, path, xi=xi, seed=11 if mode == "random" else None)
    assert ws.tiled == (path == "tiled")
    ref = _reference(model, task, start, actions, xi=xi, members=got.get("members"))
    _assert_matches(got, ref)
    _assert_discriminating(_reference(model, task, start, actions, xi=xi))
    if mode == "random":
        assert bool(((got["members"] >= 0) & (got["members"] < ensemble_size)).all())


@pytest.mark.parametrize("path", ["tiled", "fallback"])
def test_log_std_head_rolls_out_like_torch(path):
    """The Gaussian head bounding the log-std (s_max 0.1, below what the std head can hold), both paths."""
    model, task = _model("walker-3x512-gauss", std_param="log-std", s_max=0.1)
    start = _task_data(task.name)[0]
    actions = _actions(task)
    xi = torch.randn(5, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    got, ws = _run(model, task, start, actions, "fixed", path, xi=xi)
    assert ws.tiled == (path == "tiled")
    ref = _reference(model, task, start, actions, xi=xi)
    _assert_matches(got, ref)
    std_head = _reference(_model("walker-3x512-gauss", s_max=0.1)[0], task, start, actions, xi=xi)
    assert float((std_head["obs"] - ref["obs"]).abs().max()) > 100 * OBS_TOL * _scale(ref["obs"])


@pytest.mark.parametrize("path", ["tiled", "fallback"])
def test_drawn_noise_is_the_materialized_noise(path):
    """In-kernel draws equal draw_noise()'s, per seed, on both paths; they are standard normal."""
    model, task = _model("walker-3x512-gauss")
    start, actions = _task_data(task.name)[0], _actions(task)
    params = ensemble_mlp.params_from_torch(model)
    seed = wp.array([21], dtype=wp.int32, device="cpu")
    xi = torch.empty(5, B * P, T, task.obs_dim)
    rollout.draw_noise(params, seed, wp.from_torch(xi))
    for mode in rollout.MEMBER_MODES:
        got, _ = _run(model, task, start, actions, mode, path, seed=seed)
        _assert_matches(got, _reference(model, task, start, actions, xi=xi, members=got.get("members")))
    # The seed lives in a device array: changing it in place changes the draw.
    before, _ = _run(model, task, start, actions, "fixed", path, seed=seed)
    seed.fill_(22)
    after, _ = _run(model, task, start, actions, "fixed", path, seed=seed)
    assert float((after["obs"] - before["obs"]).abs().max()) > 100 * OBS_TOL
    # Statistics of a larger draw: 5 x 200 x 6 x 25 = 150000 samples, standard errors ~0.003.
    big = torch.empty(5, 200, T, task.obs_dim)
    rollout.draw_noise(params, 3, wp.from_torch(big))
    assert abs(float(big.mean())) < 0.02 and abs(float(big.std()) - 1.0) < 0.02
    assert abs(float(torch.corrcoef(torch.stack([big[:, :, :-1].flatten(), big[:, :, 1:].flatten()]))[0, 1])) < 0.02


def test_random_members_are_seeded_and_spread():
    model, task = _model("cartpole-2x128-det")
    start = _task_data(task.name)[0]
    actions = random_actions(task, (B, 250, 1), seed=3).contiguous()
    a, _ = _run(model, task, start, actions, "random", seed=4)
    b, _ = _run(model, task, start, actions, "random", seed=4)
    c, _ = _run(model, task, start, actions, "random", seed=5)
    assert torch.equal(a["members"], b["members"]) and torch.equal(a["returns"], b["returns"])
    assert not torch.equal(a["members"], c["members"])
    counts = torch.bincount(a["members"].flatten().long(), minlength=5)
    assert int(counts.min()) > 100 - 40 and int(counts.max()) < 100 + 40  # 500 draws, sd ~9 per member
    ref = _reference(model, task, start, actions, members=a["members"])
    torch.testing.assert_close(a["returns"], ref["returns"], rtol=0.0, atol=RETURN_TOL)


@pytest.mark.parametrize("block_dim", [4, 32])
def test_tiled_rollout_with_several_lanes_per_block(block_dim):
    """CPU blocks of several lanes (fewer and more lanes than rows) run the barrier and per-lane
    reward code that CUDA runs; results equal the one-lane CPU block's."""
    model, task = _model("cartpole-2x128-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    one, _ = _run(model, task, start, actions, "random", seed=7)
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        many, _ = _run(model, task, start, actions, "random", seed=7, tiling=rollout.TileConfig(block_dim=block_dim))
    finally:
        wp.config.enable_cpu_blocks = previous
    for key in ("returns", "rewards", "obs", "members"):
        torch.testing.assert_close(many[key], one[key], rtol=0.0, atol=0.0)


@pytest.mark.parametrize("path", ["tiled", "fallback"])
def test_nan_member_makes_every_return_non_finite(path):
    model, task = _model("cartpole-2x128-det")
    with torch.no_grad():
        model.biases[0][2, 0] = float("nan")  # member 2 predicts NaN from the first step
    start, actions = _task_data(task.name)[0], _actions(task)
    got, _ = _run(model, task, start, actions, "fixed", path)
    assert bool(torch.isnan(got["member_returns"][2]).all())
    assert bool(torch.isfinite(got["member_returns"][[0, 1, 3, 4]]).all())
    assert bool(torch.isnan(got["returns"]).all()) and bool(torch.isnan(got["rewards"]).all())
    _assert_matches(got, _reference(model, task, start, actions))


@pytest.mark.parametrize("path", ["tiled", "fallback"])
def test_exploding_model_and_unread_nan_are_reported(path):
    model, task = _model("cartpole-2x128-det")
    start = _task_data(task.name)[0]
    with torch.no_grad():
        model.weights[-1].mul_(1e30)  # predictions overflow to inf, then inf - inf = NaN
    got, _ = _run(model, task, start, _actions(task), "fixed", path)
    assert not bool(torch.isfinite(got["returns"]).any())
    # A NaN in an entry the reward does not read (the cart velocity, obs[3]) still scores NaN,
    # although task.reward of that observation is finite.
    model, task = _model("cartpole-2x128-det")
    with torch.no_grad():
        model.biases[-1][0, 3] = float("nan")  # member 0's cart-velocity output
    actions = _actions(task, t=1)
    got, _ = _run(model, task, start, actions, "fixed", path)
    assert bool(torch.isnan(got["member_returns"][0]).all())
    assert bool(torch.isfinite(got["member_returns"][1:]).all())
    assert bool(torch.isfinite(task.reward(got["obs"][0, :, 0], actions.reshape(B * P, 1, 1)[:, 0])).all())


def test_guard_raises_before_compiling_and_auto_falls_back():
    task = get_task("humanoid-stand")
    torch.manual_seed(0)
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=5, hidden_layers=4, hidden_units=512,
                        activation="elu", head="gaussian", dt=0.025)
    params = ensemble_mlp.params_from_torch(model)
    big = rollout.TileConfig(rows=64)  # (64, 512) tiles: ~400 KiB, over the 256 KiB CPU arena
    key_count = len(rollout._FUSED_KERNELS)
    with pytest.raises(ValueError, match=r"4x512 gaussian network .* bytes of shared memory .* above the 262144"):
        rollout.check_rollout_tiled(params, big)
    with pytest.raises(ValueError, match="shared memory"):
        rollout.allocate_rollout_workspace(params, B, P, 2, path="tiled", tiling=big)
    with pytest.raises(ValueError, match="chunk"):
        rollout.check_rollout_tiled(params, rollout.TileConfig(chunk=24))
    assert len(rollout._FUSED_KERNELS) == key_count  # nothing was built
    rollout.check_rollout_tiled(params)  # the default tiles fit (146 KB)
    # "auto" takes the fallback when the tiles do not fit, and it computes the same rollout.
    start = torch.randn(B, task.obs_dim, generator=torch.Generator().manual_seed(0))
    start[:, 21] = 1.5  # standing head height, so that rewards are not all 0
    start[:, 36] = 1.0
    actions = 0.1 * _actions(task, t=2)
    xi = torch.randn(5, B * P, 2, task.obs_dim, generator=torch.Generator().manual_seed(1))
    got, ws = _run(model, task, start, actions, "fixed", "auto", xi=xi, tiling=big)
    assert not ws.tiled
    ref = _reference(model, task, start, actions, xi=xi)
    _assert_matches(got, ref)
    assert float(ref["returns"].max()) > 0.1


def test_host_function_rejects_bad_arguments():
    model, task = _model("cartpole-2x128-det")
    params = ensemble_mlp.params_from_torch(model)
    start, actions = _task_data(task.name)[0], _actions(task)
    ws = rollout.allocate_rollout_workspace(params, B, P, T)
    ret = wp.from_torch(torch.empty(B, P))
    with pytest.raises(ValueError, match="actions"):
        rollout.ensemble_rollout(params, task.name, wp.from_torch(start), wp.from_torch(actions[:, :, :4].contiguous()),
                                 ret, ws)
    with pytest.raises(ValueError, match="obs_dim, act_dim"):
        rollout.ensemble_rollout(params, "walker-walk", wp.from_torch(start), wp.from_torch(actions), ret, ws)
    with pytest.raises(ValueError, match="xi must be None"):
        rollout.ensemble_rollout(params, task.name, wp.from_torch(start), wp.from_torch(actions), ret, ws,
                                 xi=wp.from_torch(torch.zeros(5, B * P, T, 5)))
    with pytest.raises(ValueError, match="seed is required"):
        random_ws = rollout.allocate_rollout_workspace(params, B, P, T, "random")
        rollout.ensemble_rollout(params, task.name, wp.from_torch(start), wp.from_torch(actions), ret, random_ws)
    with pytest.raises(ValueError, match="member_mode"):
        rollout.allocate_rollout_workspace(params, B, P, T, "mean")
    with pytest.raises(ValueError, match="TileConfig.rows"):
        rollout.TileConfig(rows=0)


def _warp_shared_bytes(kernel, block_dim: int = 1) -> int:
    """Warp's own count of a loaded kernel's shared memory, from the .meta of the module's cache entry
    as loaded (its content hash and ``block_dim``: not another GEMM variant's or an older source's)."""
    entry = kernel.module.get_module_identifier(block_dim=block_dim)
    pattern = os.path.join(wp.config.kernel_cache_dir, "**", entry, "*.meta")
    key = f"{kernel.get_mangled_name()}_cuda_kernel_forward_smem_bytes"
    found = {json.load(open(f)).get(key) for f in glob.glob(pattern, recursive=True)} - {None}
    assert len(found) == 1, (pattern, found)
    return found.pop()


@pytest.mark.parametrize("case", CASES)
def test_shared_estimate_matches_warp(case):
    model, task = _model(case)
    params = ensemble_mlp.params_from_torch(model)
    fn, _ = rewards.task_reward_func(task.name)
    tiling = rollout.TileConfig()
    kernel = rollout._fused_kernel(fn, task.obs_dim, task.act_dim, model.hidden_units, model.hidden_layers,
                                   model.gaussian, tiling.rows, tiling.chunk)
    kernel.module.load(wp.get_device("cpu"), block_dim=1)  # from the cache (the rollout tests built it)
    assert rollout.rollout_shared_bytes(params, tiling) == _warp_shared_bytes(kernel)


def test_backend_implements_the_protocol():
    model, task = _model("walker-3x256-det")
    start = start_of(task, [advanced_env(task, seed=s) for s in (1, 2)])
    actions = _actions(task)
    dyn = WarpEnsembleDynamics(model, task)
    assert isinstance(dyn, Dynamics) and dyn.plan_dt == model.dt
    assert dyn.warm_up()  # tiled
    out = dyn.rollout(start, actions, need_obs=True)
    assert dyn.tiled
    ref = _reference(model, task, start.obs, actions)
    torch.testing.assert_close(out.rewards, ref["rewards"], rtol=0.0, atol=REWARD_TOL)
    torch.testing.assert_close(out.member_returns, ref["member_returns"], rtol=0.0, atol=RETURN_TOL)
    mean_obs = ref["obs"].mean(0).reshape(B, P, T, -1)
    torch.testing.assert_close(out.obs, mean_obs, rtol=0.0, atol=OBS_TOL * _scale(mean_obs))
    again = dyn.rollout(start, actions)  # cached buffers; earlier results are not overwritten
    torch.testing.assert_close(again.rewards, out.rewards, rtol=0.0, atol=0.0)
    assert again.obs is None
    # Random mode: every sequence's return is one member's, and the seed advances between calls.
    rnd = WarpEnsembleDynamics(model, task, member_mode="random", seed=3)
    first, second = rnd.rollout(start, actions).rewards.sum(-1), rnd.rollout(start, actions).rewards.sum(-1)
    dist = (first[None] - ref["member_returns"]).abs().min(0).values
    assert float(dist.max()) < RETURN_TOL
    assert not torch.equal(first, second)
    assert rnd.rollout(start, actions).member_returns is None
    with pytest.raises(ValueError, match="member_mode"):
        WarpEnsembleDynamics(model, task, member_mode="mean")
    with pytest.raises(ValueError, match="task"):
        WarpEnsembleDynamics(model, get_task("cartpole-swingup"))


@pytest.mark.parametrize("name,chunk,stage_rows,subs", [
    ("walker-3x256-det", 32, 0, (32, 16)),  # whole chunks; the input layer's 16-row ones beside 32-row ones
    ("walker-3x256-det", 32, 3, (2, 2)),  # the largest divisor of each chunk <= 3
    ("cartpole-4x64-det", 16, 12, (8, 8)),  # depth 4 (w3), the input layer in the hidden layers' chunk
])
def test_weight_staging_rows_do_not_change_the_result(name, chunk, stage_rows, subs):
    """Staging each weight slice in smaller register tiles (TileConfig.stage_rows, default 8) or whole (0)
    moves the same numbers into shared memory: bitwise the default's rollout."""
    model, task = _model(name)
    start, actions = _task_data(task.name)[0], _actions(task)
    default, _ = _run(model, task, start, actions, "fixed", "tiled", tiling=rollout.TileConfig(8, chunk, 128, stage_rows=8))
    other, _ = _run(model, task, start, actions, "fixed", "tiled",
                    tiling=rollout.TileConfig(8, chunk, 128, stage_rows=stage_rows))
    for key in default:
        torch.testing.assert_close(other[key], default[key], rtol=0.0, atol=0.0, equal_nan=True)
    shape = (task.obs_dim, task.act_dim, model.hidden_units, model.hidden_layers, False, 8, chunk)
    assert subs in {k[10:12] for k in rollout._FUSED_KERNELS if k[1:8] == shape}
    assert rollout.stage_rows_for(12, 32) == 8 and rollout.stage_rows_for(0, 32) == 32 and rollout.stage_rows_for(48, 32) == 32


@pytest.mark.parametrize("rows,act_rows", [(4, 4), (12, 6)])
def test_row_counts_below_and_off_eight_match_the_reference(rows, act_rows):
    """rows = 4 (below the 8 rows auto takes, for more blocks at B = 1) and 12 (activated 6 rows at a time:
    the largest divisor <= ACT_ROWS) give the reference's rollout."""
    from warpmb.kernels.rollout_fused import act_rows_for
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    got, ws = _run(model, task, start, actions, "fixed", "tiled", tiling=rollout.TileConfig(rows=rows, chunk=32))
    assert ws.tiled and ws.tiling.rows == rows and act_rows_for(rows) == act_rows
    _assert_matches(got, _reference(model, task, start, actions))


def test_wide_chunks_stream_the_input_layer_in_its_own_chunks():
    """chunk > 16: hidden layers stream 64-row chunks, the 31-wide input layer 16-row ones (input_chunk);
    the result equals the torch reference and Warp's shared-memory count equals the estimate."""
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    tiling = rollout.TileConfig(rows=8, chunk=64)
    assert rollout.input_chunk(tiling.chunk) == 16
    got, ws = _run(model, task, start, actions, "fixed", "tiled", tiling=tiling)
    assert ws.tiled
    _assert_matches(got, _reference(model, task, start, actions))
    params = ensemble_mlp.params_from_torch(model)
    fn, _ = rewards.task_reward_func(task.name)
    kernel = rollout._fused_kernel(fn, task.obs_dim, task.act_dim, 256, 3, False, tiling.rows, tiling.chunk)
    kernel.module.load(wp.get_device("cpu"), block_dim=1)
    assert rollout.rollout_shared_bytes(params, tiling) == _warp_shared_bytes(kernel)


@pytest.mark.parametrize("case,seqs,expect", [
    ("cartpole-2x128-det", 200, (8, 32, 256)),      # B = 1 x 200 particles: 125 blocks of 8 rows
    ("cartpole-2x128-det", 3200, (64, 32, 256)),    # B = 16: 250 blocks of 64 rows cover 132 SMs
    ("walker-3x256-det", 1000, (32, 32, 256)),      # B = 5 (evaluate): 160 blocks of 32 rows
    ("walker-3x512-gauss", 12800, (16, 32, 256)),   # 32 or 64 rows of 512-wide tiles exceed shared memory
])
def test_auto_tiling_rule(case, seqs, expect):
    """The largest block (rows) that still gives every one of 132 SMs (an H100) a block and fits; on
    the CPU device auto_tiling itself keeps the default."""
    model, _ = _model(case)
    params = ensemble_mlp.params_from_torch(model)
    got = rollout.pick_tiling(params, seqs, n_sm=132)
    assert (got.rows, got.chunk, got.block_dim) == expect
    rollout.check_rollout_tiled(params, got)
    assert rollout.auto_tiling(params, seqs) == rollout.TileConfig()


PAPER_TASKS = {"cartpole": "cartpole-swingup", "finger": "finger-spin", "ball_in_cup": "ball_in_cup-catch",
               "walker": "walker-walk", "humanoid": "humanoid-stand"}


@pytest.mark.parametrize("kind", ["det", "stoch"])
@pytest.mark.parametrize("domain", list(PAPER_TASKS))
def test_every_paper_network_rolls_out_tiled_like_torch(domain, kind):
    """Each task's paper network (appendix table: width, depth, activation, head, time step), 5 members,
    a small batch: the tiled path runs (the block fits) and equals the torch loop at the stated tolerances."""
    from warpmb.config import paper_model
    task = get_task(PAPER_TASKS[domain])
    m = paper_model(domain, kind)
    start, mean, std = _task_data(task.name)
    torch.manual_seed(1)
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=m.ensemble_size, hidden_layers=m.hidden_layers,
                        hidden_units=m.hidden_units, activation=m.activation, head=m.head, dt=m.dt,
                        s_min=0.01, s_max=0.8)
    model.set_normalization(torch.cat([mean, torch.zeros(task.act_dim)]), torch.cat([std, torch.ones(task.act_dim)]),
                            torch.zeros(task.obs_dim), 5.0 * std)
    actions = random_actions(task, (B, 2, 3), seed=2).contiguous()
    xi = None
    if model.gaussian:
        xi = torch.randn(m.ensemble_size, B * 2, 3, task.obs_dim, generator=torch.Generator().manual_seed(3))
    got, ws = _run(model, task, start, actions, "fixed", "tiled", xi=xi)
    assert ws.tiled
    _assert_matches(got, _reference(model, task, start, actions, xi=xi))


def test_tile_config_precision_parses_and_names_itself():
    tc = rollout.TileConfig.parse("8,32,128,tf32")
    assert (tc.rows, tc.chunk, tc.block_dim, tc.precision) == (8, 32, 128, "tf32")
    assert str(tc) == "8x32x128-tf32" and rollout.TileConfig.parse(str(tc)) == tc
    assert rollout.TileConfig.parse("8x32x128") == rollout.TileConfig(8, 32, 128, "fp32")
    with pytest.raises(ValueError, match="TileConfig.precision 'bf8' is not known; allowed: fp32, tf32, fp16, bf16"):
        rollout.TileConfig.parse("8,32,128,bf8")


def test_tf32_rollout_compiles_and_on_the_cpu_computes_in_fp32():
    """The TF32 variant is its own module with the same results where TF32 is not honoured (the CPU;
    tests/test_gpu.py compares it with torch on CUDA at TF32 tolerances)."""
    model, task = _model("walker-3x512-gauss")
    start, actions = _task_data(task.name)[0], _actions(task)
    xi = torch.randn(model.ensemble_size, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    fp32, _ = _run(model, task, start, actions, xi=xi)
    tf32, ws = _run(model, task, start, actions, xi=xi, tiling=rollout.TileConfig(precision="tf32"))
    assert ws.tiled and ws.tiling.precision == "tf32"
    for k in fp32:
        torch.testing.assert_close(tf32[k], fp32[k], rtol=0.0, atol=0.0, equal_nan=True)
    params = ensemble_mlp.params_from_torch(model)
    assert rollout.auto_tiling(params, 10, "tf32") == rollout.TileConfig(precision="tf32")
    keys = {k for k in rollout._FUSED_KERNELS if k[1:8] == (task.obs_dim, task.act_dim, 512, 3, True, 16, 16)}
    assert {k[8] for k in keys} == {"fp32", "tf32"}  # two modules: the precision is in the kernel's key


LOW_OBS_TOL, LOW_REWARD_TOL, LOW_RETURN_TOL = 5e-5, 1e-5, 5e-5
"""Mixed precision against the torch reference at the same precision (observations x scale): both
round the same fp32 quantities to 16 bits and accumulate in fp32 in different orders, so an entry next
to a rounding boundary can round one 16-bit ulp apart and carry that on. Measured here over 6 steps:
observations <= 1.3e-5 x scale (walker 3x512 Gaussian, fp16; <= 2e-6 elsewhere), rewards <= 1.8e-6,
returns <= 1.1e-5; the same rollouts differ from the fp32 reference by 4.6x (that fp16 case) to 500x more."""


@pytest.mark.parametrize("precision", rollout.LOW_PRECISIONS)
@pytest.mark.parametrize("case", ["walker-3x256-det", "walker-3x512-gauss", "cartpole-4x64-det"])
def test_mixed_precision_rollout_matches_torch_at_that_precision(case, precision):
    """fp16/bf16 matmul inputs with fp32 accumulation (TileConfig.precision): the tiled rollout equals
    the torch reference that rounds the same inputs (EnsembleMLP.forward(low_weights=...)), and is
    farther from the fp32 rollout than from it (the rounding is really done)."""
    model, task = _model(case)
    start, actions = _task_data(task.name)[0], _actions(task)
    xi = None
    if model.gaussian:
        xi = torch.randn(model.ensemble_size, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    got, ws = _run(model, task, start, actions, xi=xi, tiling=rollout.TileConfig(8, 32 if case != "cartpole-4x64-det" else 16,
                                                                                 precision=precision))
    assert ws.tiled and ws.low_weights is not None and ws.low_weights[0].dtype == rollout.storage_dtype(precision)
    ref = _reference(model, task, start, actions, xi=xi, low_weights=model.low_precision_weights(precision))
    fp32 = _reference(model, task, start, actions, xi=xi)
    scale = _scale(ref["obs"])
    torch.testing.assert_close(got["obs"], ref["obs"], rtol=0.0, atol=LOW_OBS_TOL * scale, equal_nan=True)
    torch.testing.assert_close(got["rewards"], ref["rewards"], rtol=0.0, atol=LOW_REWARD_TOL, equal_nan=True)
    torch.testing.assert_close(got["member_returns"], ref["member_returns"], rtol=0.0, atol=LOW_RETURN_TOL, equal_nan=True)
    err = float((got["obs"] - ref["obs"]).abs().max())
    assert float((got["obs"] - fp32["obs"]).abs().max()) > max(3 * err, 2e-6 * scale)


def test_mixed_precision_sees_weight_updates_and_fits_where_fp32_does_not():
    """The 16-bit weights are rounded from the fp32 parameters before every launch (an in-place update
    shows in the next rollout), and the smaller tiles (rollout_shared_bytes, Warp's own count) fit a
    block that fp32's do not."""
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    params = ensemble_mlp.params_from_torch(model)
    tiling = rollout.TileConfig(8, 32, precision="fp16")
    ws = rollout.allocate_rollout_workspace(params, B, P, T, "fixed", "tiled", tiling)
    ret = torch.zeros(B, P)
    dev = lambda x: wp.from_torch(x.contiguous())  # noqa: E731
    rollout.ensemble_rollout(params, task.name, dev(start), dev(actions), wp.from_torch(ret), ws)
    first = ret.clone()
    with torch.no_grad():
        model.biases[-1].add_(0.5)  # in place: the zero-copy views see it
    rollout.ensemble_rollout(params, task.name, dev(start), dev(actions), wp.from_torch(ret), ws)
    ref = _reference(model, task, start, actions, low_weights=model.low_precision_weights("fp16"))
    torch.testing.assert_close(ret, ref["returns"], rtol=0.0, atol=LOW_RETURN_TOL)
    assert float((ret - first).abs().max()) > 0.01
    with torch.no_grad():
        model.weights[1].mul_(-1.0)  # the weights too: the 16-bit copies are refreshed, not kept
    rollout.ensemble_rollout(params, task.name, dev(start), dev(actions), wp.from_torch(ret), ws)
    ref = _reference(model, task, start, actions, low_weights=model.low_precision_weights("fp16"))
    torch.testing.assert_close(ret, ref["returns"], rtol=0.0, atol=LOW_RETURN_TOL)
    for precision in rollout.LOW_PRECISIONS:
        fn, _ = rewards.task_reward_func(task.name)
        tl = rollout.TileConfig(8, 64, precision=precision)
        kernel = rollout._fused_kernel(fn, task.obs_dim, task.act_dim, 256, 3, False, tl.rows, tl.chunk, precision)
        rollout.warm_up_rollout(params, task.name, "tiled", tl)
        kernel.module.load(wp.get_device("cpu"), block_dim=1)
        assert rollout.rollout_shared_bytes(params, tl) == _warp_shared_bytes(kernel)
    big = rollout.TileConfig(64, 32, 256)
    need32 = rollout.rollout_shared_bytes(params, big)
    need16 = rollout.rollout_shared_bytes(params, dataclasses.replace(big, precision="bf16"))
    assert need16 < 0.75 * need32
    with pytest.raises(ValueError, match="needs .* bytes of shared memory"):
        rollout.check_rollout_tiled(params, big, limit_bytes=need16 + 16)
    rollout.check_rollout_tiled(params, dataclasses.replace(big, precision="bf16"), limit_bytes=need16 + 16)


REGISTER = rollout.TileConfig(16, 16, 128, gemm="register")
"""The register GEMM (kernels/dense_layer.py) for the hidden layers and (walker, not cartpole: register_head)
the head, on the CPU's one-lane blocks."""


@pytest.mark.parametrize("mode", rollout.MEMBER_MODES)
@pytest.mark.parametrize("case", CASES)
def test_register_gemm_rolls_out_like_torch(case, mode):
    """TileConfig.gemm "register": the same tolerances as the scalar GEMM's against the torch loop, in
    both member modes; its kernel is another module than the scalar GEMM's (the GEMM is in the key)."""
    model, task = _model(case)
    start, actions = _task_data(task.name)[0], _actions(task)
    xi = None
    if model.gaussian:
        xi = torch.randn(5, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    got, ws = _run(model, task, start, actions, mode, xi=xi, seed=11 if mode == "random" else None, tiling=REGISTER)
    assert ws.tiled and ws.tiling.gemm == "register"
    _assert_matches(got, _reference(model, task, start, actions, xi=xi, members=got.get("members")))
    params = ensemble_mlp.params_from_torch(model)
    scalar = dataclasses.replace(REGISTER, gemm="scalar")
    assert rollout._fused_kernel_for(params, task.name, REGISTER)[0] is not rollout._fused_kernel_for(
        params, task.name, scalar)[0]


@pytest.mark.parametrize("block_dim", [64, 256])
def test_register_gemm_with_gpu_blocks_of_lanes(block_dim):
    """CPU blocks of 64 and 256 lanes: the warp layouts of CUDA (dense_layer splits the rows and columns
    over 2 or 8 warps of 32 lanes) give the one-lane block's results to the last bit (every output
    sums its products in the same order)."""
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    tiling = rollout.TileConfig(32, 32, block_dim, gemm="register")
    one, _ = _run(model, task, start, actions, "fixed", tiling=tiling)
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = True
    try:
        many, _ = _run(model, task, start, actions, "fixed", tiling=tiling)
    finally:
        wp.config.enable_cpu_blocks = previous
    for key in ("returns", "rewards", "obs"):
        torch.testing.assert_close(many[key], one[key], rtol=0.0, atol=0.0)
    _assert_matches(many, _reference(model, task, start, actions))


@pytest.mark.parametrize("precision", rollout.LOW_PRECISIONS)
def test_register_gemm_at_mixed_precision_matches_torch_at_that_precision(precision):
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    got, ws = _run(model, task, start, actions, tiling=dataclasses.replace(REGISTER, precision=precision))
    assert ws.tiled and ws.low_weights is not None
    ref = _reference(model, task, start, actions, low_weights=model.low_precision_weights(precision))
    scale = _scale(ref["obs"])
    torch.testing.assert_close(got["obs"], ref["obs"], rtol=0.0, atol=LOW_OBS_TOL * scale)
    torch.testing.assert_close(got["member_returns"], ref["member_returns"], rtol=0.0, atol=LOW_RETURN_TOL)
    fp32 = _reference(model, task, start, actions)
    assert float((got["obs"] - fp32["obs"]).abs().max()) > 3 * float((got["obs"] - ref["obs"]).abs().max())


def test_register_gemm_head_is_padded_per_launch_and_may_be_wider_than_the_layers():
    """The register GEMM's head (where register_head: walker's, not cartpole's) reads a zero-padded copy
    of the head's weights (RolloutWorkspace.head, head_width columns): refreshed before every launch, so
    an in-place update of the head shows in the next rollout; and a Gaussian head wider than the hidden
    layers (walker 2x32: 48 outputs, 64 padded columns > 32) streams through slices of its own, counted
    as Warp counts them."""
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task)
    params = ensemble_mlp.params_from_torch(model)
    ws = rollout.allocate_rollout_workspace(params, B, P, T, "fixed", "tiled", REGISTER)
    assert ws.head[0].shape == (5, 256, rollout.head_width(task.obs_dim)) == (5, 256, 32)
    assert rollout.register_head(24) and rollout.register_head(48) and not rollout.register_head(5)
    cart = ensemble_mlp.params_from_torch(_model("cartpole-2x128-det")[0])
    assert rollout.allocate_rollout_workspace(cart, B, P, T, "fixed", "tiled", REGISTER).head is None
    ret = torch.zeros(B, P)
    dev = lambda x: wp.from_torch(x.contiguous())  # noqa: E731
    rollout.ensemble_rollout(params, task.name, dev(start), dev(actions), wp.from_torch(ret), ws)
    first = ret.clone()
    with torch.no_grad():
        model.weights[-1].mul_(0.5)
        model.biases[-1].add_(0.5)
    rollout.ensemble_rollout(params, task.name, dev(start), dev(actions), wp.from_torch(ret), ws)
    torch.testing.assert_close(ret, _reference(model, task, start, actions)["returns"], rtol=0.0, atol=RETURN_TOL)
    assert float((ret - first).abs().max()) > 0.01

    name, _, _, activation, _, dt = CASES["walker-3x512-gauss"]
    torch.manual_seed(3)
    narrow = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=5, hidden_layers=2, hidden_units=32,
                         activation=activation, head="gaussian", dt=dt, s_min=0.01, s_max=0.8)
    _, mean, std = _task_data(name)
    narrow.set_normalization(torch.cat([mean, torch.zeros(task.act_dim)]), torch.cat([std, torch.ones(task.act_dim)]),
                             torch.zeros(task.obs_dim), 5.0 * std)
    xi = torch.randn(5, B * P, T, task.obs_dim, generator=torch.Generator().manual_seed(5))
    got, ws = _run(narrow, task, start, actions, xi=xi, tiling=REGISTER)
    assert ws.tiled and ws.head[0].shape == (5, 32, 64)
    _assert_matches(got, _reference(narrow, task, start, actions, xi=xi))
    params = ensemble_mlp.params_from_torch(narrow)
    kernel = rollout._fused_kernel_for(params, task.name, REGISTER)[0]
    kernel.module.load(wp.get_device("cpu"), block_dim=1)
    assert rollout.rollout_shared_bytes(params, REGISTER) == _warp_shared_bytes(kernel)


@pytest.mark.parametrize("case", ["walker-3x256-det", "walker-3x512-gauss", "cartpole-2x128-det"])
def test_register_gemm_shared_estimate_matches_warp(case):
    """No pre-activation tile, no hidden biases and no input-layer chunk, but two weight slices: the
    count (rollout_shared_bytes) equals Warp's own, and it is below the scalar GEMM's."""
    model, task = _model(case)
    params = ensemble_mlp.params_from_torch(model)
    kernel = rollout._fused_kernel_for(params, task.name, REGISTER)[0]
    rollout.warm_up_rollout(params, task.name, "tiled", REGISTER)
    kernel.module.load(wp.get_device("cpu"), block_dim=1)
    assert rollout.rollout_shared_bytes(params, REGISTER) == _warp_shared_bytes(kernel)
    big = rollout.TileConfig(64, 32, 256, gemm="register")
    assert rollout.rollout_shared_bytes(params, big) < rollout.rollout_shared_bytes(
        params, dataclasses.replace(big, gemm="scalar"))


def test_register_gemm_names_itself_and_refuses_what_it_cannot_run():
    tc = rollout.TileConfig.parse("64,16,256,register")
    assert (tc.rows, tc.chunk, tc.block_dim, tc.gemm, tc.precision) == (64, 16, 256, "register", "fp32")
    assert str(tc) == "64x16x256-register" and rollout.TileConfig.parse(str(tc)) == tc
    low = rollout.TileConfig.parse("32x32x256-register-bf16")
    assert (low.gemm, low.precision, str(low)) == ("register", "bf16", "32x32x256-register-bf16")
    assert rollout.TileConfig.parse("8,32,128").gemm != "register"
    with pytest.raises(ValueError, match="must be three integers rows,chunk,block_dim, optionally 'register'"):
        rollout.TileConfig.parse("8,32,register,fp16")
    with pytest.raises(ValueError, match="tiling '8,32,128,fast': TileConfig.precision 'fast' is not known"):
        rollout.TileConfig.parse("8,32,128,fast")
    with pytest.raises(ValueError, match="precision 'tf32' needs WARPMB_GEMM=mathdx or auto \\(the register GEMM"):
        rollout.gemm_for("tf32", "register")
    assert rollout.gemm_for("fp16", "register") == "register"
    model, task = _model("cartpole-2x128-det")
    params = ensemble_mlp.params_from_torch(model)
    with pytest.raises(ValueError, match="computes in fp32, fp16 or bf16, not tf32"):
        rollout.check_rollout_tiled(params, rollout.TileConfig(8, 32, 128, "tf32", gemm="register"))
    with pytest.raises(ValueError, match="a chunk that is a multiple of 4 \\(got 2\\)"):
        rollout.check_rollout_tiled(params, rollout.TileConfig(8, 2, 128, gemm="register"))
    with pytest.raises(ValueError, match="whole warps per block \\(got block_dim 48\\)"):
        rollout.check_rollout_tiled(params, rollout.TileConfig(8, 16, 48, gemm="register"))
    narrow = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=48, head="deterministic", dt=0.01)
    with pytest.raises(ValueError, match="a hidden width that is a multiple of 32 \\(got 48\\)"):
        rollout.check_rollout_tiled(ensemble_mlp.params_from_torch(narrow), rollout.TileConfig(8, 16, 128, gemm="register"))


def test_import_reads_no_environment_and_leaves_warp_uninitialised():
    """Importing the rollout API (and the modules that import it) reads no WARPMB_* variable and does not
    initialise Warp: a bad value is refused when a TileConfig is made (or init_warp runs), not at import."""
    code = ("import warpmb.kernels.rollout as r, warpmb.kernels as k, warpmb.bench, warpmb.planner_warp\n"
            "from warp._src import context\n"
            "assert context.runtime is None, 'Warp initialised at import'\n"
            "for f in (r.TileConfig, k.init_warp):\n"
            "    try:\n"
            "        f()\n"
            "    except ValueError as e:\n"
            "        print(e)\n")
    env = dict(os.environ, WARPMB_GEMM="cublas", WARPMB_STAGE_ROWS="x", WARPMB_MIN_BLOCKS="0",
               WARPMB_CUDA_OUTPUT="sass")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "WARPMB_GEMM='cublas' is not allowed" in out.stdout
    assert "WARPMB_CUDA_OUTPUT='sass' is not allowed" in out.stdout
