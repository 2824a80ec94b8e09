"""GPU checks: mujoco-warp on CUDA (horizon loop in a CUDA graph) agrees with C MuJoCo's rollout."""

import pytest
import torch

from warpmb.backends.mujoco_c import MujocoCRollout
from warpmb.backends.mujoco_warp import MujocoWarp
from warpmb.tasks import TASK_NAMES, get_task

from .helpers import advanced_env, random_actions, start_of

# float32 mujoco-warp vs float64 C MuJoCo after 10 plan steps (absolute, in observation units).
# Walker velocities drift by ~1e-3 rad/s over 40 contact-rich physics steps in float32 (3.5e-4
# measured on Warp's CPU device); humanoid contacts are chaotic in float32 (NOTES), so the
# humanoid is compared over its first 3 plan steps only.
OBS_ATOL = {"walker-stand": 5e-3, "walker-walk": 5e-3, "walker-run": 5e-3, "humanoid-stand": 5e-3}
DEFAULT_ATOL = 1e-3


@pytest.mark.gpu
@pytest.mark.parametrize("name", TASK_NAMES)
def test_mujoco_warp_cuda_graph_matches_c_rollout(name):
    task = get_task(name)
    envs = [advanced_env(task, seed=s) for s in (1, 2)]
    start = start_of(task, envs, "cuda")
    t = 3 if name == "humanoid-stand" else 10
    acts = random_actions(task, (2, 8, t))
    ref = MujocoCRollout(task, task.control_dt).rollout(start, acts, need_obs=True)
    mw = MujocoWarp(task, task.control_dt, "cuda")
    out = mw.rollout(start, acts.cuda(), need_obs=True)
    assert mw._graph is not None
    again = mw.rollout(start, acts.cuda(), need_obs=True)  # replaying the graph resets every world
    torch.testing.assert_close(again.obs, out.obs, rtol=0, atol=0)
    err = (out.obs.cpu() - ref.obs).abs().amax(dim=(0, 1, 3))
    print(f"{name}: max |obs error| per plan step {err.tolist()}")
    torch.testing.assert_close(out.obs.cpu(), ref.obs, rtol=0, atol=OBS_ATOL.get(name, DEFAULT_ATOL))
    torch.testing.assert_close(out.rewards.cpu(), ref.rewards, rtol=0, atol=1e-3)
