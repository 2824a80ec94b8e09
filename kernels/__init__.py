"""Warp kernels of warpmb (installed as ``warpmb.kernels``) and their thin typed launch wrappers."""

import os

import warp as wp

CUDA_OUTPUTS: tuple[str, ...] = ("cubin", "ptx", "auto")
"""Values of ``WARPMB_CUDA_OUTPUT``, the form Warp compiles CUDA modules to. ``cubin`` (default): machine
code for the GPU's own architecture, so tile_matmul's cuBLASDx GEMMs are generated for it (sm_90 on an
H100) and ``precision="tf32"`` is honoured. ``auto`` is Warp's own choice, which on a driver newer than
Warp's toolkit is PTX for sm_75: cuBLASDx then targets sm_75 and TF32 silently falls back to fp32.
``ptx``: PTX at Warp's PTX target architecture."""


CUDA_OUTPUT: str = os.environ.get("WARPMB_CUDA_OUTPUT", "cubin")
"""This process's choice (one of CUDA_OUTPUTS)."""
if CUDA_OUTPUT not in CUDA_OUTPUTS:
    raise ValueError(f"WARPMB_CUDA_OUTPUT={CUDA_OUTPUT!r} is not allowed; use one of {', '.join(CUDA_OUTPUTS)}")
wp.config.cuda_output = None if CUDA_OUTPUT == "auto" else CUDA_OUTPUT
wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no banner or per-module load lines
wp.init()  # zero-copy views of torch tensors (wp.from_torch) need an initialised runtime
