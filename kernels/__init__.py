"""Warp kernels of warpmb (installed as ``warpmb.kernels``) and their thin typed launch wrappers.

Importing this package or any of its modules reads no environment variable and does not initialise
Warp: init_warp() does both, where a device is first needed (params_from_torch, the rollout's workspace
and ahead-of-time compile, the Warp planner and mujoco-warp backends call it).
"""

import contextlib
import os
import sys
import tempfile

import warp as wp

CUDA_OUTPUTS: tuple[str, ...] = ("cubin", "ptx", "auto")
"""Values of ``WARPMB_CUDA_OUTPUT``, the form Warp compiles CUDA modules to. ``cubin`` (default): machine
code for the GPU's own architecture, so tile_matmul's cuBLASDx GEMMs are generated for it (sm_90 on an
H100) and ``precision="tf32"`` is honoured. ``auto`` is Warp's own choice, which on a driver newer than
Warp's toolkit is PTX for sm_75: cuBLASDx then targets sm_75 and TF32 silently falls back to fp32.
``ptx``: PTX at Warp's PTX target architecture."""

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no banner or per-module load lines

_cuda_output: str | None = None
"""The value init_warp applied (None before its first call)."""


def choice_from_env(name: str, default: str, allowed: tuple[str, ...]) -> str:
    """The environment variable ``name`` (``default`` when unset), read now; ValueError naming it and the
    allowed values when it is not one of ``allowed``."""
    text = os.environ.get(name, default)
    if text not in allowed:
        raise ValueError(f"{name}={text!r} is not allowed; use one of {', '.join(allowed)}")
    return text


def cuda_output_from_env() -> str:
    """``WARPMB_CUDA_OUTPUT`` ("cubin" when unset), read now; ValueError when not one of CUDA_OUTPUTS."""
    return choice_from_env("WARPMB_CUDA_OUTPUT", "cubin", CUDA_OUTPUTS)


def init_warp() -> None:
    """Apply ``WARPMB_CUDA_OUTPUT`` to ``wp.config.cuda_output`` (at the first call; later calls keep that
    value) and initialise Warp's runtime (zero-copy views of torch tensors, wp.from_torch, need it).
    Cheap after the first call; call it before Warp first compiles or loads a CUDA module."""
    global _cuda_output
    if _cuda_output is None:
        value = cuda_output_from_env()
        wp.config.cuda_output = None if value == "auto" else value
        _cuda_output = value
        with _without_driver_warning():
            wp.init()
    else:
        wp.init()


CUDA_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"
"""What Warp's native library prints at initialisation on a machine without a GPU driver."""


@contextlib.contextmanager
def _without_driver_warning():
    """Drops Warp's missing-driver warning (written by its native library to file descriptor 2) where torch
    sees no CUDA device either: the run says once that it uses the CPU (warpmb.devices); everything else
    Warp prints at initialisation passes through. With a CUDA device the warning would mean something
    and is left alone."""
    import torch
    if torch.cuda.is_available():
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
            kept = "".join(line for line in text.splitlines(True) if CUDA_DRIVER_WARNING not in line)
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()


def __getattr__(name: str):
    """CUDA_OUTPUT: this process's choice (one of CUDA_OUTPUTS): the value init_warp applied, or before
    its first call the one it would apply."""
    if name == "CUDA_OUTPUT":
        return _cuda_output if _cuda_output is not None else cuda_output_from_env()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
