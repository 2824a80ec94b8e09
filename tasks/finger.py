"""Finger spin: spin the hinged body fast with the two-link finger (dm_control ``finger.spin``).

Observation (9): position = [proximal [rad], distal [rad], tip x, z relative to the hinge [m]],
velocity = [proximal, distal, hinge [rad/s]], touch = log(1 + [top, bottom touch force]).

Reward (dense, replaces dm_control's sparse one): dm_control pays 1 when the hinge velocity is at
most -15 rad/s and 0 otherwise. The dense reward keeps that set at 1 and ramps linearly to 0 at a
hinge velocity of 0, so that the planner sees how close it is to spinning fast enough:
``tolerance(hinge_velocity, bounds=(-inf, -15), margin=15, sigmoid='linear', value_at_margin=0)``.
"""

from __future__ import annotations

import torch

from .base import Task
from .rewards import tolerance

_SPIN_VELOCITY = 15.0  # [rad/s] dm_control's threshold (spinning in the negative direction)
_HINGE_DAMPING = 0.03  # [N m s/rad] dm_control's Spin.initialize_episode sets this on the hinge


class FingerSpin(Task):
    name = "finger-spin"
    domain, dm_task, xml_file = "finger", "spin", "finger.xml"
    time_limit = 20.0
    obs_fields = (("position", 4), ("velocity", 3), ("touch", 2))

    def edit_model(self, model):
        model.dof_damping[model.joint("hinge").dofadr[0]] = _HINGE_DAMPING

    def observation(self, qpos, qvel, sensordata):
        s = {n: sensordata[..., self.sensor_index(n)] for n in
             ("proximal", "distal", "tip", "spinner", "proximal_velocity", "distal_velocity",
              "hinge_velocity", "touchtop", "touchbottom")}
        tip = s["tip"][..., [0, 2]] - s["spinner"][..., [0, 2]]
        return torch.cat([s["proximal"], s["distal"], tip, s["proximal_velocity"], s["distal_velocity"],
                          s["hinge_velocity"], torch.log1p(s["touchtop"]), torch.log1p(s["touchbottom"])], dim=-1)

    def _reward(self, obs, act):
        return tolerance(obs[..., 6], bounds=(-float("inf"), -_SPIN_VELOCITY), margin=_SPIN_VELOCITY,
                         sigmoid="linear", value_at_margin=0.0)
