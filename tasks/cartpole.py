"""Cartpole swingup: swing the pole up and balance it, cart centred (dm_control ``cartpole.swingup``).

Observation (5): position = [cart x [m], cos(pole angle), sin(pole angle)], velocity = [cart [m/s],
pole [rad/s]]. Reward: dm_control's smooth swingup reward, unchanged (dense, in [0, 1]).
"""

from __future__ import annotations

import torch

from .base import Task
from .rewards import tolerance

_CART_MARGIN = 2.0  # [m] distance from the centre where `centered` drops to 0.1
_ANGULAR_VELOCITY_MARGIN = 5.0  # [rad/s] where `small_velocity` drops to 0.1


class CartpoleSwingup(Task):
    name = "cartpole-swingup"
    domain, dm_task, xml_file = "cartpole", "swingup", "cartpole.xml"
    time_limit = 10.0
    obs_fields = (("position", 3), ("velocity", 2))

    def observation(self, qpos, qvel, sensordata):
        angle = qpos[..., 1:2]
        return torch.cat([qpos[..., 0:1], torch.cos(angle), torch.sin(angle), qvel[..., 0:2]], dim=-1)

    def _reward(self, obs, act):
        upright = (obs[..., 1] + 1.0) / 2.0
        centered = (1.0 + tolerance(obs[..., 0], margin=_CART_MARGIN)) / 2.0
        small_control = tolerance(act[..., 0], margin=1.0, value_at_margin=0.0, sigmoid="quadratic")
        small_control = (4.0 + small_control) / 5.0
        small_velocity = (1.0 + tolerance(obs[..., 4], margin=_ANGULAR_VELOCITY_MARGIN)) / 2.0
        return upright * centered * small_control * small_velocity
