"""Warp kernels of warpmb (installed as ``warpmb.kernels``) and their thin typed launch wrappers."""

import warp as wp

wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no banner or per-module load lines
wp.init()  # zero-copy views of torch tensors (wp.from_torch) need an initialised runtime
