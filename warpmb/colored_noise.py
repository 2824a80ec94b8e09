"""Colored (power-law) Gaussian noise, as iCEM samples it (Pinneri et al. 2020, "colorednoise").

The power spectral density falls as ``f ** -beta``: ``beta = 0`` is white noise, larger is smoother.
Every entry has zero mean and unit variance.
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
    # Exact unit variance: irfft weighs the DC and (even n) Nyquist terms once and the others twice.
    # (The colorednoise package's normaliser leaves the DC term out, which overshoots the variance
    # by up to ~20% for the short control-point sequences used here.)
    coef = torch.full_like(s, 4.0)
    coef[0] = 2.0
    if n % 2 == 0:
        coef[-1] = 2.0
    norm = math.sqrt(float((coef * s**2).sum())) / n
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


def colored_noise_matrix(n: int, beta: float) -> torch.Tensor:
    """The linear map from m = n i.i.d. standard normals to one colored sequence of length n.

    ``colored_noise`` is linear in its normals: y = irfft(s * (z_re + i z_im)) / norm, with the DC
    (and, for even n, the Nyquist) real part scaled by sqrt(2) and their imaginary parts zero. Keeping
    only the normals that reach the output (every real part, the imaginary parts of 0 < k < n / 2)
    leaves m = n of them, and ``M @ z`` with z ~ N(0, I_m) has exactly the distribution of
    ``colored_noise((n,), beta)``. The columns are ordered as colored_noise draws them: the n // 2 + 1
    real parts, then the imaginary parts of k = 1 .. n // 2 (n odd) or n // 2 - 1 (n even).

    Args:
      n: sequence length >= 1.
      beta: exponent >= 0 of the power spectrum.
    Returns:
      (n, m) float64 tensor, m = n.
    """
    if beta < 0:
        raise ValueError(f"beta={beta} must be >= 0")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n={n!r} must be an int >= 1")
    if n == 1:
        return torch.ones(1, 1, dtype=torch.float64)
    f = torch.fft.rfftfreq(n, dtype=torch.float64)
    f[0] = 1.0 / n
    s = f ** (-beta / 2.0)
    k = f.numel()
    coef = torch.full_like(s, 4.0)
    coef[0] = 2.0
    if n % 2 == 0:
        coef[-1] = 2.0
    norm = math.sqrt(float((coef * s**2).sum())) / n
    real_scale = s.clone()
    real_scale[0] *= math.sqrt(2.0)
    if n % 2 == 0:
        real_scale[-1] *= math.sqrt(2.0)
    imag_idx = torch.arange(1, k - 1 if n % 2 == 0 else k)
    m = k + imag_idx.numel()
    spec = torch.zeros(m, k, dtype=torch.complex128)
    spec[torch.arange(k), torch.arange(k)] = real_scale.to(torch.complex128)
    spec[k + torch.arange(imag_idx.numel()), imag_idx] = 1j * s[imag_idx].to(torch.complex128)
    cols = torch.fft.irfft(spec, n=n, dim=-1) / norm  # (m, n): column j of M is row j here
    return cols.T.contiguous()
