"""Device choice for every entry point: ``--device cpu|cuda|cuda:N``; default GPU if present, else CPU."""

from __future__ import annotations

import re
import sys

import torch


def resolve_device(arg: str | None, *, announce: bool = True) -> torch.device:
    """The torch device for ``arg``; ``None`` picks CUDA when available, else the CPU, with a notice.

    Raises:
      ValueError: ``arg`` is not cpu/cuda/cuda:N, or names CUDA on a machine without it.
    """
    if arg is None:
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if announce:
            what = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "no CUDA device found"
            print(f"warpmb: using device {dev} ({what}); pass --device to choose", file=sys.stderr)
        return dev
    if not re.fullmatch(r"cpu|cuda(:\d+)?", arg):
        raise ValueError(f"--device {arg!r} is not valid; allowed: cpu, cuda, cuda:N")
    dev = torch.device(arg)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {arg} was requested but CUDA is not available on this machine; use --device cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"--device {arg}: only {torch.cuda.device_count()} CUDA device(s) present")
    return dev


def device_name(dev: torch.device) -> str:
    """A human-readable name of the device (the GPU's model, or the CPU's)."""
    if dev.type == "cuda":
        return torch.cuda.get_device_name(dev)
    import platform
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return f"CPU: {line.split(':', 1)[1].strip()}"
    except OSError:
        pass
    return f"CPU: {platform.processor() or platform.machine()}"
