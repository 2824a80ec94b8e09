"""The benchmark's tasks, one file per domain, and their registry.

>>> from warpmb.tasks import get_task
>>> get_task("walker-walk").obs_dim
25
"""

from __future__ import annotations

from .ball_in_cup import BallInCupCatch
from .base import Sensor, Task
from .cartpole import CartpoleSwingup
from .finger import FingerSpin
from .humanoid import HumanoidStand
from .walker import WalkerRun, WalkerStand, WalkerWalk

_TASK_TYPES: dict[str, type[Task]] = {t.name: t for t in (
    CartpoleSwingup, FingerSpin, BallInCupCatch, WalkerStand, WalkerWalk, WalkerRun, HumanoidStand)}

TASK_NAMES: tuple[str, ...] = tuple(_TASK_TYPES)
_CACHE: dict[str, Task] = {}


def get_task(name: str) -> Task:
    """The task called ``name`` (one of ``TASK_NAMES``); raises ValueError listing them otherwise."""
    if name not in _TASK_TYPES:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASK_NAMES)}")
    if name not in _CACHE:
        _CACHE[name] = _TASK_TYPES[name]()
    return _CACHE[name]


__all__ = ["Task", "Sensor", "TASK_NAMES", "get_task"]
