"""Planar walker: stand, walk (1 m/s) and run (8 m/s) (dm_control ``walker.stand/walk/run``).

Observation (25): orientations = [xx, xz] of the rotation matrix of each of the 7 bodies (torso,
right thigh/leg/foot, left thigh/leg/foot), height = torso z [m], velocity = qvel (9), and, beyond
dm_control's observation, horizontal_velocity = x velocity of the torso subtree's centre of mass
[m/s], which the reward needs. The torso's upright cosine (zz) equals its xx for a planar body.

Reward: dm_control's, unchanged (dense, in [0, 1]).
"""

from __future__ import annotations

import torch

from .base import Sensor, Task
from .rewards import tolerance

_STAND_HEIGHT = 1.2  # [m] torso height above which `standing` is 1
_WALK_SPEED = 1.0  # [m/s]
_RUN_SPEED = 8.0  # [m/s]
_BODIES = ("torso", "right_thigh", "right_leg", "right_foot", "left_thigh", "left_leg", "left_foot")

_SENSORS = tuple(
    Sensor(f"frame{axis}axis", f"warpmb_{body}_{axis}", "xbody", body)
    for body in _BODIES for axis in ("x", "z")
) + (Sensor("framepos", "warpmb_torso_pos", "xbody", "torso"),)


class _Walker(Task):
    domain, xml_file = "walker", "walker.xml"
    time_limit = 25.0
    obs_fields = (("orientations", 14), ("height", 1), ("velocity", 9), ("horizontal_velocity", 1))
    extra_sensors = _SENSORS
    base_dt = 0.005  # [s] fine enough for the time-step ablation's 1/200 s
    warp_sizes = (32, 128)
    move_speed: float

    def extra_observation(self, physics):
        return [physics.horizontal_velocity()]

    def observation(self, qpos, qvel, sensordata):
        parts = []
        for body in _BODIES:
            parts.append(sensordata[..., self.sensor_index(f"warpmb_{body}_x")][..., 0:1])
            parts.append(sensordata[..., self.sensor_index(f"warpmb_{body}_z")][..., 0:1])
        parts.append(sensordata[..., self.sensor_index("warpmb_torso_pos")][..., 2:3])
        parts.append(qvel)
        parts.append(sensordata[..., self.sensor_index("torso_subtreelinvel")][..., 0:1])
        return torch.cat(parts, dim=-1)

    def _reward(self, obs, act):
        height, upright, speed = obs[..., 14], obs[..., 0], obs[..., 24]
        standing = tolerance(height, bounds=(_STAND_HEIGHT, float("inf")), margin=_STAND_HEIGHT / 2)
        stand_reward = (3.0 * standing + (1.0 + upright) / 2.0) / 4.0
        if self.move_speed == 0:
            return stand_reward
        move = tolerance(speed, bounds=(self.move_speed, float("inf")), margin=self.move_speed / 2,
                         value_at_margin=0.5, sigmoid="linear")
        return stand_reward * (5.0 * move + 1.0) / 6.0


class WalkerStand(_Walker):
    name, dm_task, move_speed = "walker-stand", "stand", 0.0


class WalkerWalk(_Walker):
    name, dm_task, move_speed = "walker-walk", "walk", _WALK_SPEED


class WalkerRun(_Walker):
    name, dm_task, move_speed = "walker-run", "run", _RUN_SPEED
