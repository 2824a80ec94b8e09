"""Ball in cup catch: swing the ball on its string into the cup (dm_control ``ball_in_cup.catch``).

Observation (8): position = [cup x, cup z, ball x, ball z] (slide joints [m], relative to the bodies'
rest positions), velocity = their rates [m/s].

Reward (dense, replaces dm_control's sparse one): dm_control pays 1 while the ball centre lies in
the box |dx|, |dz| < 0.025 m around the cup's target site. The dense reward is a function of the
euclidean ball-to-target distance d: 1 for d <= 0.025 m (the disc inscribed in that box), then a
gaussian falling to 0.1 at d = 0.025 + 0.3 m (the string length):
``tolerance(d, bounds=(0, 0.025), margin=0.3, sigmoid='gaussian')``.
"""

from __future__ import annotations

import torch

from .base import Task
from .rewards import tolerance

_TARGET_OFFSET_Z = 0.6 - 0.05 - 0.2  # [m] cup body z + target site z - ball body z at rest
_IN_TARGET = 0.05 - 0.025  # [m] target half-size minus ball radius
_STRING_LENGTH = 0.3  # [m]


class BallInCupCatch(Task):
    name = "ball_in_cup-catch"
    domain, dm_task, xml_file = "ball_in_cup", "catch", "ball_in_cup.xml"
    time_limit = 20.0
    obs_fields = (("position", 4), ("velocity", 4))

    def observation(self, qpos, qvel, sensordata):
        return torch.cat([qpos[..., 0:4], qvel[..., 0:4]], dim=-1)

    def _reward(self, obs, act):
        dx = obs[..., 0] - obs[..., 2]
        dz = obs[..., 1] + _TARGET_OFFSET_Z - obs[..., 3]
        dist = torch.sqrt(dx * dx + dz * dz)
        return tolerance(dist, bounds=(0.0, _IN_TARGET), margin=_STRING_LENGTH)
