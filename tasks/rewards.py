"""Batched torch versions of dm_control's ``rewards.tolerance`` (the sigmoids the tasks use).

Same definitions as ``dm_control.utils.rewards`` so that a task's dense reward equals dm_control's
wherever the reward is the same; ``tests/test_tasks.py`` checks this on sampled values.
"""

from __future__ import annotations

import math

import torch

_SIGMOIDS = ("gaussian", "linear", "quadratic")


def _sigmoid(d: torch.Tensor, value_at_1: float, sigmoid: str) -> torch.Tensor:
    """Returns 1 at ``d == 0`` and ``value_at_1`` at ``|d| == 1``; ``d`` is a distance in margins."""
    if sigmoid == "gaussian":
        scale = math.sqrt(-2.0 * math.log(value_at_1))
        return torch.exp(-0.5 * (d * scale) ** 2)
    if sigmoid == "linear":
        scaled = d * (1.0 - value_at_1)
        return torch.where(scaled.abs() < 1.0, 1.0 - scaled, torch.zeros_like(scaled))
    if sigmoid == "quadratic":
        scaled = d * math.sqrt(1.0 - value_at_1)
        return torch.where(scaled.abs() < 1.0, 1.0 - scaled**2, torch.zeros_like(scaled))
    raise ValueError(f"sigmoid={sigmoid!r} is not supported; allowed: {', '.join(_SIGMOIDS)}")


def tolerance(
    x: torch.Tensor,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = 0.1,
) -> torch.Tensor:
    """1 where ``bounds[0] <= x <= bounds[1]``, decaying to ``value_at_margin`` one ``margin`` away.

    Args:
      x: any shape.
    Returns:
      tensor of the shape of ``x``, values in [0, 1].
    """
    lower, upper = bounds
    if lower > upper:
        raise ValueError(f"bounds={bounds}: the lower bound must be <= the upper bound")
    if margin < 0:
        raise ValueError(f"margin={margin} must be >= 0")
    in_bounds = (x >= lower) & (x <= upper)
    if margin == 0:
        return in_bounds.to(x.dtype)
    d = torch.where(x < lower, lower - x, x - upper) / margin
    return torch.where(in_bounds, torch.ones_like(x), _sigmoid(d, value_at_margin, sigmoid))
