"""True-model backends: C MuJoCo's rollout vs plain mj_step, and mujoco-warp (Warp CPU) vs C MuJoCo."""

import mujoco
import numpy as np
import pytest
import torch

from warpmb.backends import TRUE_BACKENDS, make_true_dynamics
from warpmb.backends.mujoco_c import MujocoCRollout
from warpmb.tasks import get_task

from .helpers import advanced_env, random_actions, start_of


@pytest.mark.parametrize("name", ["cartpole-swingup", "ball_in_cup-catch", "walker-walk"])
def test_c_rollout_equals_mj_step(name):
    """Both are C MuJoCo in float64 from the same full-physics state and warm start: equal to rounding."""
    task = get_task(name)
    envs = [advanced_env(task, seed=s) for s in (4, 5)]
    start = start_of(task, envs)
    plan_dt = 2 * task.control_dt
    acts = random_actions(task, (2, 3, 6))
    ro = MujocoCRollout(task, plan_dt, nthread=2).rollout(start, acts, need_obs=True)
    m = task.model
    d = mujoco.MjData(m)
    n = task.substeps(plan_dt)
    for b in range(2):
        for p in range(3):
            mujoco.mj_setState(m, d, start.physics[b], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            d.qacc_warmstart[:] = start.warmstart[b]
            for k in range(6):
                d.ctrl[:] = acts[b, p, k].double().numpy()
                for _ in range(n):
                    mujoco.mj_step(m, d)
                np.testing.assert_allclose(ro.obs[b, p, k].numpy(),
                                           task.observation(*(torch.tensor(x)[None] for x in (
                                               d.qpos, d.qvel, _sensors_now(m, d, task))))[0].float().numpy(),
                                           rtol=0, atol=1e-6)


def _sensors_now(m, d, task):
    """Sensors of the current state as the backends define them (pos/vel now, acc from the last step)."""
    acc = d.sensordata.copy()
    d2 = mujoco.MjData(m)
    mujoco.mj_copyData(d2, m, d)
    mujoco.mj_forward(m, d2)
    return np.where(task.acc_sensor_mask, acc, d2.sensordata)


def test_rollouts_are_reproducible_and_independent_of_the_batch_layout():
    task = get_task("walker-walk")
    envs = [advanced_env(task, seed=s) for s in (1, 2)]
    start = start_of(task, envs)
    dyn = MujocoCRollout(task, task.control_dt, nthread=2)
    acts = random_actions(task, (2, 4, 5))
    a = dyn.rollout(start, acts).rewards
    b = dyn.rollout(start, acts).rewards
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    one = MujocoCRollout(task, task.control_dt, nthread=1).rollout(
        start_of(task, envs[1:]), acts[1:2]).rewards
    torch.testing.assert_close(one[0], a[1], rtol=0, atol=0)


def test_unknown_backend_and_bad_plan_step_are_refused():
    task = get_task("cartpole-swingup")
    with pytest.raises(ValueError, match="known: mujoco-warp, mujoco-c"):
        make_true_dynamics("brax", task, 0.01, "cpu")
    with pytest.raises(ValueError, match="plan_dt=0.015 s must be a positive multiple of"):
        make_true_dynamics("mujoco-c", task, 0.015, "cpu")
    assert TRUE_BACKENDS == ("mujoco-warp", "mujoco-c")


# float32 mujoco-warp (Warp CPU device) vs float64 C MuJoCo, absolute, in observation units, after
# the given number of plan steps. Measured here: cartpole 2e-6 after 50 steps, finger 2e-6, ball in
# cup 2.5e-6, walker 1e-4 after 50 steps (velocities; 3.5e-4 worst over 16 sequences); humanoid
# contacts are chaotic in float32 (NOTES: diverges after ~100 steps), so it is compared early.
WARP_CASES = [("cartpole-swingup", 30, 1e-5), ("finger-spin", 30, 1e-4), ("ball_in_cup-catch", 10, 1e-4),
              ("walker-walk", 10, 2e-3), ("humanoid-stand", 3, 1e-3)]


@pytest.mark.slow
@pytest.mark.parametrize("name,steps,atol", WARP_CASES)
def test_mujoco_warp_cpu_matches_c_rollout(name, steps, atol):
    pytest.importorskip("mujoco_warp")
    task = get_task(name)
    envs = [advanced_env(task, seed=s) for s in (1, 2)]
    start = start_of(task, envs)
    acts = random_actions(task, (2, 3, steps))
    ref = MujocoCRollout(task, task.control_dt).rollout(start, acts, need_obs=True)
    mw = make_true_dynamics("mujoco-warp", task, task.control_dt, "cpu")
    out = mw.rollout(start, acts, need_obs=True)
    torch.testing.assert_close(out.obs, ref.obs, rtol=0, atol=atol)
    torch.testing.assert_close(out.rewards, ref.rewards, rtol=0, atol=atol)
    again = mw.rollout(start, acts, need_obs=True)  # every world is reset to its start state
    torch.testing.assert_close(again.obs, out.obs, rtol=0, atol=0)
