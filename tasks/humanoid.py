"""Humanoid stand: get up and stand still (dm_control ``humanoid.stand``).

Observation (67): joint_angles = qpos[7:] (21), head_height [m] (1), extremities = left hand, left
foot, right hand, right foot positions in the torso frame [m] (12), torso_vertical = the world z
axis in the torso frame (3), com_velocity = torso subtree centre-of-mass velocity [m/s] (3),
velocity = qvel (27).

Reward: dm_control's, unchanged (dense, in [0, 1]).
"""

from __future__ import annotations

import torch

from .base import Sensor, Task
from .rewards import tolerance

_STAND_HEIGHT = 1.4  # [m] head height above which `standing` is 1
_LIMBS = ("left_hand", "left_foot", "right_hand", "right_foot")

_SENSORS = (
    Sensor("framepos", "warpmb_head_pos", "xbody", "head"),
    *(Sensor("framepos", f"warpmb_{limb}_pos", "xbody", limb, "xbody", "torso") for limb in _LIMBS),
    *(Sensor(f"frame{axis}axis", f"warpmb_torso_{axis}", "xbody", "torso") for axis in ("x", "y", "z")),
)


class HumanoidStand(Task):
    name = "humanoid-stand"
    domain, dm_task, xml_file = "humanoid", "stand", "humanoid.xml"
    time_limit = 25.0
    obs_fields = (("joint_angles", 21), ("head_height", 1), ("extremities", 12), ("torso_vertical", 3),
                  ("com_velocity", 3), ("velocity", 27))
    extra_sensors = _SENSORS
    base_dt = 0.005  # [s] the physics step
    warp_sizes = (64, 256)  # a fallen humanoid touches the floor with many bodies at once

    def observation(self, qpos, qvel, sensordata):
        sd = lambda name: sensordata[..., self.sensor_index(name)]  # noqa: E731
        return torch.cat([
            qpos[..., 7:],
            sd("warpmb_head_pos")[..., 2:3],
            *(sd(f"warpmb_{limb}_pos") for limb in _LIMBS),
            *(sd(f"warpmb_torso_{axis}")[..., 2:3] for axis in ("x", "y", "z")),
            sd("torso_subtreelinvel"),
            qvel,
        ], dim=-1)

    def _reward(self, obs, act):
        head_height, upright = obs[..., 21], obs[..., 36]
        standing = tolerance(head_height, bounds=(_STAND_HEIGHT, float("inf")), margin=_STAND_HEIGHT / 4)
        upright = tolerance(upright, bounds=(0.9, float("inf")), sigmoid="linear", margin=1.9, value_at_margin=0.0)
        small_control = tolerance(act, margin=1.0, value_at_margin=0.0, sigmoid="quadratic").mean(dim=-1)
        small_control = (4.0 + small_control) / 5.0
        dont_move = tolerance(obs[..., 37:39], margin=2.0).mean(dim=-1)
        return small_control * standing * upright * dont_move
