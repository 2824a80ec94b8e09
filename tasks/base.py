"""The task protocol shared by every domain file.

A task is dm_control's model and reset distribution, a flat observation vector in a documented
layout, and a dense reward in [0, 1] that is a pure function of (observation, action). The same
``reward`` serves the real environment, the true-model planner and the learned-model planner.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "disable")  # dm_control must not open a display to load a task.

import mujoco
import numpy as np
import torch
from dm_control import suite
from dm_control.rl import control
from dm_control.suite import common as dm_common


@dataclass(frozen=True)
class Sensor:
    """An MJCF sensor appended to dm_control's model so an observation can be read off sensordata.

    Sensors only read the state; they do not change the dynamics. ``attrs`` are the MJCF attributes,
    e.g. ``Sensor("framepos", "head_pos", objtype="xbody", objname="head")``.
    """

    tag: str
    name: str
    objtype: str
    objname: str
    reftype: str = ""
    refname: str = ""

    def mjcf(self) -> str:
        ref = f' reftype="{self.reftype}" refname="{self.refname}"' if self.reftype else ""
        return f'<{self.tag} name="{self.name}" objtype="{self.objtype}" objname="{self.objname}"{ref}/>'


class Task:
    """Base class of the seven tasks; subclasses live in one file per domain.

    Subclasses set the class attributes and implement ``observation`` and ``reward``.
    """

    name: str  #: e.g. "walker-walk"
    domain: str  #: dm_control domain, e.g. "walker"
    dm_task: str  #: dm_control task, e.g. "walk"
    xml_file: str  #: the domain's MJCF file inside dm_control/suite
    time_limit: float  #: episode length [s], dm_control's time limit
    control_dt: float = 0.01  #: period of one executed action in the real environment [s]
    base_dt: float = 0.01  #: time step at which datasets are recorded [s] (divides control_dt)
    obs_fields: tuple[tuple[str, int], ...]  #: (name, size) in the order of the flat observation
    extra_sensors: tuple[Sensor, ...] = ()  #: sensors added to read the observation off a rollout
    warp_sizes: tuple[int | None, int | None] = (None, None)  #: mujoco-warp (nconmax, njmax) per world

    # ----------------------------------------------------------------------------------------- model
    @functools.cached_property
    def model(self) -> mujoco.MjModel:
        """dm_control's model of the domain, with ``extra_sensors`` appended and ``edit_model`` applied."""
        xml = dm_common.read_model(self.xml_file)
        xml = xml.decode() if isinstance(xml, bytes) else xml
        if self.extra_sensors:
            tags = "".join(s.mjcf() for s in self.extra_sensors)
            head, tail = xml.rsplit("</mujoco>", 1)
            xml = f"{head}<sensor>{tags}</sensor>\n</mujoco>{tail}"
        model = mujoco.MjModel.from_xml_string(xml, dm_common.ASSETS)
        self.edit_model(model)
        return model

    def edit_model(self, model: mujoco.MjModel) -> None:
        """Applies the model changes dm_control's ``initialize_episode`` makes (default: none)."""

    @functools.cached_property
    def physics_dt(self) -> float:
        """The simulator's time step [s]."""
        return float(self.model.opt.timestep)

    def substeps(self, dt: float, what: str = "dt") -> int:
        """Number of physics steps in ``dt`` seconds; ``dt`` must be a multiple of the physics step."""
        n = round(dt / self.physics_dt)
        if n < 1 or abs(n * self.physics_dt - dt) > 1e-9:
            raise ValueError(f"{what}={dt} s must be a positive multiple of {self.name}'s physics "
                             f"time step {self.physics_dt} s")
        return n

    @property
    def obs_dim(self) -> int:
        return sum(size for _, size in self.obs_fields)

    @property
    def act_dim(self) -> int:
        return int(self.model.nu)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each (act_dim,)."""
        r = self.model.actuator_ctrlrange
        return r[:, 0].copy(), r[:, 1].copy()

    @property
    def episode_steps(self) -> int:
        """Number of executed actions in a full episode."""
        return round(self.time_limit / self.control_dt)

    def sensor_index(self, name: str) -> slice:
        """The slice of ``sensordata`` that holds sensor ``name``."""
        s = self.model.sensor(name)
        return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

    @functools.cached_property
    def acc_sensor_mask(self) -> np.ndarray:
        """(nsensordata,) bool: entries computed in the acceleration stage (forces, touch)."""
        mask = np.zeros(self.model.nsensordata, dtype=bool)
        for i in range(self.model.nsensor):
            if self.model.sensor_needstage[i] == mujoco.mjtStage.mjSTAGE_ACC:
                adr, dim = self.model.sensor_adr[i], self.model.sensor_dim[i]
                mask[adr:adr + dim] = True
        return mask

    # ----------------------------------------------------------------------- dm_control environment
    def make_env(self, random: int | np.random.RandomState | None) -> control.Environment:
        """dm_control's environment of this task (its reset distribution is seeded by ``random``)."""
        return suite.load(self.domain, self.dm_task, task_kwargs={"random": random})

    def observe_physics(self, env: control.Environment) -> np.ndarray:
        """(obs_dim,) float64: dm_control's observation, flattened in order, plus ``extra_observation``."""
        parts = [np.ravel(v) for v in env.task.get_observation(env.physics).values()]
        parts += [np.ravel(v) for v in self.extra_observation(env.physics)]
        return np.concatenate(parts).astype(np.float64)

    def extra_observation(self, physics) -> list[np.ndarray]:
        """Quantities appended to dm_control's observation that the reward needs (default: none)."""
        return []

    # ------------------------------------------------------------------ observation and reward
    def observation(self, qpos: torch.Tensor, qvel: torch.Tensor, sensordata: torch.Tensor) -> torch.Tensor:
        """Observation from simulator state, batched.

        Args:
          qpos: (..., nq), qvel: (..., nv), sensordata: (..., nsensordata) of the same state.
        Returns:
          (..., obs_dim), the layout of ``observe_physics``.
        """
        raise NotImplementedError

    def reward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Dense reward in [0, 1] after applying ``act`` and observing ``obs``.

        On physically possible observations it is ``_reward``; the clamp only bounds what a
        learned model's off-manifold prediction (e.g. a cosine above 1) could earn.

        Args:
          obs: (..., obs_dim), act: (..., act_dim).
        Returns:
          (...,).
        """
        return self._reward(obs, act).clamp(0.0, 1.0)

    def _reward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """The task's reward formula (subclasses)."""
        raise NotImplementedError

    def dm_reward(self, env: control.Environment) -> float:
        """dm_control's own task reward for the environment's current physics state."""
        return float(env.task.get_reward(env.physics))

    def obs_slice(self, field: str) -> slice:
        """Slice of the flat observation that holds ``field``."""
        start = 0
        for name, size in self.obs_fields:
            if name == field:
                return slice(start, start + size)
            start += size
        raise KeyError(f"{self.name} has no observation field {field!r}; fields: {[n for n, _ in self.obs_fields]}")

    def __repr__(self) -> str:
        return f"<Task {self.name}: obs {self.obs_dim}, act {self.act_dim}, {self.time_limit} s>"
