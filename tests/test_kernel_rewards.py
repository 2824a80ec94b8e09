"""kernels/rewards.py against each task's torch reward (Task.reward, float32) on Warp's CPU device.

Tolerance: |warp - torch| <= 1e-6 (rewards lie in [0, 1]). Both sides evaluate the same float32
formula; they differ by the rounding of exp/sqrt (<= 1 ulp each, ~6e-8) and, for the humanoid, the
order of a 21-term mean, so the worst case is a few 1e-7 (measured here: <= 6e-8). NaN must appear
exactly where torch's does. Errors of the size bugs make (a wrong margin, bound, sigmoid or speed)
move rewards by 1e-3 or more; test_tolerance_sees_the_walker_speed is the negative control.

Samples per task: observations along random-action dm_control trajectories (physical states), the
same perturbed by noise of 3 standard deviations per entry and actions beyond the bounds (the
sigmoids' far branches and the clamp), a few rows pushed far out of range (cosines above 1, huge
heights) and rows of NaN, +inf and -inf.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import warp as wp

from warpmb.episodes import step_physics
from warpmb.kernels import rewards  # conftest.py sets the kernel cache and initialises Warp
from warpmb.tasks import TASK_NAMES, get_task

ATOL = 1e-6  # see the module docstring
N_STEPS = 40  # physical samples per task


def _physical_samples(task, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    env = task.make_env(seed)
    env.reset()
    rng = np.random.default_rng(seed)
    lo, hi = task.action_bounds
    n, dm_sub = task.substeps(task.control_dt), round(env.control_timestep() / task.physics_dt)
    obs, act = [], []
    for _ in range(N_STEPS):
        a = rng.uniform(lo, hi)
        step_physics(env, a, n, dm_sub, 0, task)
        obs.append(task.observe_physics(env))
        act.append(a)
    return torch.tensor(np.stack(obs), dtype=torch.float32), torch.tensor(np.stack(act), dtype=torch.float32)


def _samples(task) -> tuple[torch.Tensor, torch.Tensor]:
    obs, act = _physical_samples(task)
    g = torch.Generator().manual_seed(1)
    std = obs.std(0) + 0.1
    noisy = obs.repeat(3, 1) + 3.0 * std * torch.randn(3 * len(obs), task.obs_dim, generator=g)
    wide_act = 1.5 * (2.0 * torch.rand(3 * len(obs), task.act_dim, generator=g) - 1.0)
    far = obs[:4].clone() * torch.tensor([1.0, 10.0, -10.0, 100.0])[:, None]  # cosines > 1, huge heights
    special = torch.tensor([float("nan"), float("inf"), -float("inf")])[:, None].expand(3, task.obs_dim)
    obs_all = torch.cat([obs, noisy, far, special]).contiguous()
    act_all = torch.cat([act, wide_act, act[:4], act[:3]]).contiguous()
    return obs_all, act_all


def _warp_reward(name: str, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    out = torch.full((obs.shape[0],), -1.0)
    rewards.task_reward(name, wp.from_torch(obs), wp.from_torch(act), wp.from_torch(out))
    return out


@pytest.mark.parametrize("name", TASK_NAMES)
def test_warp_reward_matches_torch(name):
    task = get_task(name)
    obs, act = _samples(task)
    ref = task.reward(obs, act)
    got = _warp_reward(name, obs, act)
    torch.testing.assert_close(got, ref, rtol=0.0, atol=ATOL, equal_nan=True)
    finite = ref[torch.isfinite(ref)]
    assert bool(((finite >= 0) & (finite <= 1)).all())
    # The samples exercise the formula: rewards spread out, strictly inside (0, 1) somewhere.
    assert float(finite.std()) > 0.01
    assert bool(((finite > 1e-3) & (finite < 1 - 1e-3)).any())


def test_clamp_bounds_off_manifold_predictions_and_keeps_nan():
    """Cosines above 1 earn more than 1 before the clamp (cartpole upright, walker torso)."""
    # (task, {column: value}): cartpole centred and still with cos = 5; walker upright cosine 5,
    # standing tall and fast enough.
    cases = (("cartpole-swingup", {1: 5.0, 0: 0.0, 4: 0.0}), ("walker-walk", {0: 5.0, 14: 1.3, 24: 2.0}))
    for name, values in cases:
        task = get_task(name)
        obs, act = _physical_samples(task)
        for column, value in values.items():
            obs[:, column] = value
        obs[0, :] = float("nan")
        raw, ref = task._reward(obs, act), task.reward(obs, act)
        assert float(raw[1:].max()) > 1.0  # the clamp is exercised
        got = _warp_reward(name, obs, act)
        torch.testing.assert_close(got, ref, rtol=0.0, atol=ATOL, equal_nan=True)
        assert bool(torch.isnan(got[0]))


def test_tolerance_sees_the_walker_speed():
    """Negative control: walk (1 m/s) and run (8 m/s) differ by far more than the tolerance."""
    task = get_task("walker-walk")
    obs, act = _physical_samples(task)
    obs[:, 24] = torch.linspace(0.0, 10.0, len(obs))  # horizontal velocity [m/s]
    walk = _warp_reward("walker-walk", obs, act)
    run = _warp_reward("walker-run", obs, act)
    stand = _warp_reward("walker-stand", obs, act)
    assert float((walk - run).abs().max()) > 1000 * ATOL
    assert float((stand - walk).abs().max()) > 1000 * ATOL
    for name, got in (("walker-walk", walk), ("walker-run", run), ("walker-stand", stand)):
        torch.testing.assert_close(got, get_task(name).reward(obs, act), rtol=0.0, atol=ATOL)


def test_ids_and_dims_cover_the_registry():
    assert sorted(rewards.REWARD_IDS) == sorted(TASK_NAMES)
    assert sorted(rewards.REWARD_IDS.values()) == list(range(len(TASK_NAMES)))
    for name in TASK_NAMES:
        task = get_task(name)
        assert rewards.REWARD_DIMS[name] == (task.obs_dim, task.act_dim)


def test_host_function_rejects_bad_input():
    obs, act, out = torch.zeros(4, 5), torch.zeros(4, 1), torch.zeros(4)
    with pytest.raises(ValueError, match="known: cartpole-swingup"):
        rewards.task_reward("cartpole-balance", wp.from_torch(obs), wp.from_torch(act), wp.from_torch(out))
    with pytest.raises(ValueError, match="obs_dim, act_dim"):
        rewards.task_reward("walker-walk", wp.from_torch(obs), wp.from_torch(act), wp.from_torch(out))
    with pytest.raises(ValueError, match="reward_out"):
        rewards.task_reward("cartpole-swingup", wp.from_torch(obs), wp.from_torch(act), wp.from_torch(out[:3]))
