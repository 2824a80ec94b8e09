"""Colored (power-law) Gaussian noise, as iCEM samples it (Pinneri et al. 2020, "colorednoise").

The power spectral density falls as ``f ** -beta``: ``beta = 0`` is white noise, larger is smoother.
Each sequence has zero mean and unit variance in expectation.
"""

from __future__ import annotations

import math

import torch


def colored_noise(shape: tuple[int, ...], beta: float, *, generator: torch.Generator | None = None,
                  device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Samples noise whose last axis is a power-law correlated sequence.

    Args:
      shape: (..., n): the last axis is time (n >= 1).
      beta: exponent >= 0 of the power spectrum.
    Returns:
      tensor of ``shape``.
    """
    if beta < 0:
        raise ValueError(f"beta={beta} must be >= 0")
    n = shape[-1]
    if n < 1:
        raise ValueError(f"the time axis of shape={shape} must be >= 1")
    if n == 1:
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    f = torch.fft.rfftfreq(n, dtype=torch.float64)
    f[0] = 1.0 / n  # the DC term gets the amplitude of the lowest frequency
    s = f ** (-beta / 2.0)
    w = s[1:].clone()
    w[-1] *= (1 + n % 2) / 2.0  # the Nyquist term counts once for even n
    norm = 2.0 * math.sqrt(float((w**2).sum())) / n
    spec = (*shape[:-1], f.numel())
    sr = torch.randn(spec, generator=generator, device=device, dtype=torch.float64) * s.to(device)
    si = torch.randn(spec, generator=generator, device=device, dtype=torch.float64) * s.to(device)
    if n % 2 == 0:  # the Nyquist term is real
        si[..., -1] = 0.0
        sr[..., -1] *= math.sqrt(2.0)
    si[..., 0] = 0.0  # the DC term is real
    sr[..., 0] *= math.sqrt(2.0)
    y = torch.fft.irfft(torch.complex(sr, si), n=n, dim=-1) / norm
    return y.to(dtype)
