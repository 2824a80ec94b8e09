"""Every task: observation layout, reward range, agreement with dm_control's observation and reward."""

import numpy as np
import pytest
import torch

from warpmb.episodes import step_physics
from warpmb.backends.mujoco_c import MujocoCRollout
from warpmb.tasks import TASK_NAMES, get_task

from .helpers import advanced_env, start_of

SAME_REWARD_AS_DM = ("cartpole-swingup", "walker-stand", "walker-walk", "walker-run", "humanoid-stand")


def random_trajectory(task, seed, n_steps):
    """Yields (env, obs (obs_dim,), action (act_dim,)) along uniformly random actions."""
    env = task.make_env(seed)
    env.reset()
    rng = np.random.default_rng(seed)
    lo, hi = task.action_bounds
    n, dm_sub = task.substeps(task.control_dt), round(env.control_timestep() / task.physics_dt)
    for _ in range(n_steps):
        a = rng.uniform(lo, hi)
        step_physics(env, a, n, dm_sub, 0, task)
        yield env, task.observe_physics(env), a


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(ValueError, match="known tasks: cartpole-swingup, finger-spin"):
        get_task("cartpole-balance")


@pytest.mark.parametrize("name", TASK_NAMES)
def test_observation_shape_finite_and_reward_in_unit_interval(name):
    task = get_task(name)
    obs, act = zip(*[(o, a) for _, o, a in random_trajectory(task, 0, 60)])
    obs, act = torch.tensor(np.stack(obs)), torch.tensor(np.stack(act))
    assert obs.shape == (60, task.obs_dim)
    assert sum(s for _, s in task.obs_fields) == task.obs_dim
    assert torch.isfinite(obs).all()
    r = task.reward(obs, act)
    assert r.shape == (60,)
    assert ((r >= 0) & (r <= 1)).all()
    # also on arbitrary (non-physical) inputs, batched with extra leading axes
    wild = torch.randn(3, 7, task.obs_dim, dtype=torch.float64) * 5
    r = task.reward(wild, torch.rand(3, 7, task.act_dim, dtype=torch.float64) * 2 - 1)
    assert r.shape == (3, 7) and ((r >= 0) & (r <= 1)).all()


@pytest.mark.parametrize("name", SAME_REWARD_AS_DM)
def test_reward_equals_dm_control_on_sampled_states(name):
    task = get_task(name)
    ours, theirs = [], []
    for seed in (0, 1):
        for env, obs, a in random_trajectory(task, seed, 80):
            ours.append(float(task.reward(torch.tensor(obs), torch.tensor(a))))
            theirs.append(task.dm_reward(env))  # dm_control reads physics.control() == a
    # float64 on both sides: only rounding differs
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-9)
    assert np.ptp(theirs) > 1e-3, "sampled states should not all give the same reward"


def test_finger_dense_reward_is_one_exactly_where_dm_control_pays():
    task = get_task("finger-spin")
    obs = torch.zeros(7, task.obs_dim, dtype=torch.float64)
    obs[:, 6] = torch.tensor([-30.0, -15.0, -14.99, -7.5, 0.0, 5.0, 20.0])  # hinge velocity [rad/s]
    r = task.reward(obs, torch.zeros(7, 2, dtype=torch.float64))
    torch.testing.assert_close(r, torch.tensor([1.0, 1.0, 14.99 / 15, 0.5, 0.0, 0.0, 0.0], dtype=torch.float64))
    for env, o, a in random_trajectory(task, 0, 40):
        assert (float(task.reward(torch.tensor(o), torch.tensor(a))) == 1.0) == (task.dm_reward(env) == 1.0)


def test_ball_in_cup_dense_reward_is_one_only_inside_dm_controls_target():
    task = get_task("ball_in_cup-catch")
    env = task.make_env(0)
    env.reset()
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(400):  # place the ball around the target and compare with dm_control's sparse reward
        qpos = env.physics.data.qpos
        qpos[:2] = rng.uniform(-0.1, 0.1, 2)
        target_x, target_z = qpos[0], 0.6 + qpos[1] - 0.05
        qpos[2] = target_x + rng.uniform(-0.04, 0.04)
        qpos[3] = target_z - 0.2 + rng.uniform(-0.04, 0.04)
        env.physics.forward()
        dense = float(task.reward(torch.tensor(task.observe_physics(env)), torch.zeros(2, dtype=torch.float64)))
        if dense == 1.0:
            hits += 1
            assert task.dm_reward(env) == 1.0
        assert 0.0 < dense <= 1.0
    assert hits > 20


def test_finger_model_has_dm_controls_episode_edits():
    task = get_task("finger-spin")
    env = task.make_env(0)
    env.reset()
    np.testing.assert_array_equal(task.model.dof_damping, env.physics.model.dof_damping)


@pytest.mark.parametrize("name", TASK_NAMES)
def test_rollout_observations_equal_dm_control_observations(name):
    """Observations read off a C MuJoCo rollout (sensors, qpos, qvel) equal dm_control's after each step."""
    task = get_task(name)
    env = advanced_env(task, seed=3)
    start = start_of(task, [env])
    rng = np.random.default_rng(0)
    lo, hi = task.action_bounds
    acts = rng.uniform(lo, hi, (12, task.act_dim)).astype(np.float32)
    ro = MujocoCRollout(task, task.control_dt, nthread=1).rollout(start, torch.tensor(acts)[None, None], need_obs=True)
    n, dm_sub = task.substeps(task.control_dt), round(env.control_timestep() / task.physics_dt)
    want = []
    for a in acts.astype(np.float64):
        step_physics(env, a, n, dm_sub, 0, task)
        want.append(task.observe_physics(env))
    # both sides simulate in float64; the rollout's observation is cast to float32
    np.testing.assert_allclose(ro.obs[0, 0].numpy(), np.stack(want), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(ro.rewards[0, 0].numpy(),
                               task.reward(torch.tensor(np.stack(want)), torch.tensor(acts).double()).numpy(),
                               atol=1e-5)
