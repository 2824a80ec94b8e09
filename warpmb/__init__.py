"""warpmb: a GPU-batched benchmark of learned dynamics models for model-predictive agents.

Reproduces Lutter et al., "Learning Dynamics Models for Model Predictive Agents" (CoRL 2021):
the same CEM-MPC planner plans with the true simulator (mujoco-warp on the GPU, C MuJoCo on the
CPU) and with learned models, on the same task definitions (``warpmb.tasks``).
"""

import os

MUJOCO_GL_GIVEN = os.environ.get("MUJOCO_GL")
"""MUJOCO_GL as the user set it (None: unset; warpmb.render then picks egl or osmesa)."""
os.environ.setdefault("MUJOCO_GL", "disable")  # loading a dm_control task must not need a display

__version__ = "0.1.0"
