"""kernels/cem.py against torch and NumPy on Warp's CPU device.

Tolerances (fp32):
- interpolation: |kernel - numpy float64| <= 1e-6 * scale, scale = max(1, max |cp|); the kernel
  places step t in float64 and does one fp32 lerp, ~2 roundings of 6e-8 relative. At knots (step
  time = a control-point time) the action is the clipped control point, bit for bit.
- top-k and argmax: exact index equality with torch.topk / torch.argmax (distinct values; argmax
  ties resolve to the first index like torch).
- mean/std update: mean atol 1e-6 * scale (k-term fp32 sum), std atol 1e-5 * scale (two-pass
  variance and a sqrt, relative error of sqrt(var) grows as var shrinks; scale = max(1, max |x|)).
"""

from __future__ import annotations


import numpy as np
import pytest
import torch
import warp as wp

from warpmb.kernels import cem  # conftest.py sets the kernel cache and initialises Warp

DEVICE = "cpu"
INTERP_TOL = 1e-6
MEAN_TOL = 1e-6
STD_TOL = 1e-5

# (name, cp_dt [s], plan_dt [s], n_cp, T) from the paper's deterministic-model table; walker and
# humanoid plan past their last control point, which is then held.
PLANS = [
    ("cartpole", 1 / 50, 0.01, 63, 125),
    ("finger", 1 / 75, 0.01, 19, 25),
    ("ball_in_cup", 1 / 25, 0.04, 19, 19),
    ("walker", 1 / 20, 0.01, 10, 50),
    ("humanoid", 1 / 50, 0.02, 25, 30),
]


def _np_interp(cp: np.ndarray, cp_dt: float, plan_dt: float, steps: int, lo, hi) -> np.ndarray:
    """Direct float64 evaluation: np.interp holds the last value beyond the end."""
    b, p, n_cp, a = cp.shape
    t_cp = np.arange(n_cp) * cp_dt
    t_step = np.arange(steps) * plan_dt
    out = np.empty((b, p, steps, a))
    for i in range(b):
        for j in range(p):
            for d in range(a):
                out[i, j, :, d] = np.interp(t_step, t_cp, cp[i, j, :, d])
    return np.clip(out, lo, hi)


@pytest.mark.parametrize("plan", PLANS, ids=lambda p: p[0])
def test_interpolation_matches_numpy(plan):
    _, cp_dt, plan_dt, n_cp, steps = plan
    g = torch.Generator().manual_seed(0)
    n_b, n_p, n_a = 3, 4, 2
    cp = 1.5 * torch.randn(n_b, n_p, n_cp, n_a, generator=g)  # beyond the bounds often: clipping matters
    lo = torch.tensor([-1.0, -0.5])
    hi = torch.tensor([1.0, 0.8])
    out = torch.full((n_b, n_p, steps, n_a), float("nan"))
    cem.interpolate_control_points(
        wp.from_torch(cp), wp.from_torch(lo), wp.from_torch(hi), cp_dt, plan_dt, wp.from_torch(out)
    )
    ref = _np_interp(cp.double().numpy(), cp_dt, plan_dt, steps, lo.double().numpy(), hi.double().numpy())
    scale = max(1.0, float(cp.abs().max()))
    np.testing.assert_allclose(out.numpy(), ref, rtol=0.0, atol=INTERP_TOL * scale)
    assert float((out - lo).min()) >= 0.0 and float((hi - out).min()) >= 0.0

    # Knots: steps whose time is a control-point time give the clipped control point exactly.
    for t in range(steps):
        c = t * plan_dt / cp_dt
        if abs(c - round(c)) < 1e-9:
            c = min(int(round(c)), n_cp - 1)
            assert torch.equal(out[:, :, t], torch.clamp(cp[:, :, c], lo, hi)), (t, c)
    # Held beyond the end: the last control point, clipped.
    if (steps - 1) * plan_dt > (n_cp - 1) * cp_dt:
        assert torch.equal(out[:, :, -1], torch.clamp(cp[:, :, -1], lo, hi))


@pytest.mark.parametrize("n_p,k", [(200, 20), (500, 50), (37, 1), (37, 37), (2, 2)])
def test_top_k_matches_torch(n_p, k):
    n_b = 4
    g = torch.Generator().manual_seed(n_p + k)
    # Distinct values (a random permutation), spread over a wide range with both signs.
    returns = (torch.stack([torch.randperm(n_p, generator=g) for _ in range(n_b)]).float() - n_p / 2) * 3.7
    elites = torch.full((n_b, k), -1, dtype=torch.int32)
    cem.top_k_elites(wp.from_torch(returns), wp.from_torch(elites))
    ref = torch.topk(returns, k, dim=1).indices
    assert torch.equal(elites.long(), ref)  # same set, same (descending) order


def test_top_k_and_argmax_rank_nan_first_like_torch():
    returns = torch.tensor([[0.5, float("nan"), 2.0, -1.0, 3.0], [1.0, 2.0, 3.0, 4.0, float("nan")]])
    elites = torch.empty((2, 3), dtype=torch.int32)
    cem.top_k_elites(wp.from_torch(returns), wp.from_torch(elites))
    assert torch.equal(elites.long(), torch.topk(returns, 3, dim=1).indices)
    best = torch.empty(2, dtype=torch.int32)
    cem.argmax_returns(wp.from_torch(returns), wp.from_torch(best))
    assert torch.equal(best.long(), torch.argmax(returns, dim=1))


def test_argmax_matches_torch_including_ties():
    g = torch.Generator().manual_seed(5)
    returns = torch.randn(16, 200, generator=g)
    returns[3] = torch.randint(0, 4, (200,), generator=g).float()  # many ties: first index wins
    returns[7, 199] = 100.0  # best at the last index
    returns[8, 0] = 100.0  # best at the first index
    best = torch.full((16,), -1, dtype=torch.int32)
    cem.argmax_returns(wp.from_torch(returns), wp.from_torch(best))
    assert torch.equal(best.long(), torch.argmax(returns, dim=1))


def _torch_update(samples, elites, mean, std, alpha, floor):
    b, _, n_cp, n_a = samples.shape
    idx = elites.long()[:, :, None, None].expand(-1, -1, n_cp, n_a)
    chosen = torch.gather(samples.double(), 1, idx)  # (B, k, n_cp, A), float64 reference
    elite_mean = chosen.mean(dim=1)
    elite_std = chosen.std(dim=1, unbiased=False)
    new_mean = alpha * mean.double() + (1 - alpha) * elite_mean
    new_std = torch.clamp(alpha * std.double() + (1 - alpha) * elite_std, min=floor)
    return new_mean.float(), new_std.float()


@pytest.mark.parametrize("alpha", [0.0, 0.1, 1.0])
@pytest.mark.parametrize("in_place", [False, True])
def test_mean_std_update_matches_torch(alpha, in_place):
    n_b, n_p, n_cp, n_a, k = 3, 200, 10, 6, 20
    g = torch.Generator().manual_seed(7)
    samples = 2.0 * torch.randn(n_b, n_p, n_cp, n_a, generator=g)
    samples[1, :, 4, 2] = 0.3  # zero spread: the floor must act for alpha < 1
    returns = torch.randn(n_b, n_p, generator=g)
    elites = torch.topk(returns, k, dim=1).indices.int().contiguous()
    mean = torch.randn(n_b, n_cp, n_a, generator=g)
    std = torch.rand(n_b, n_cp, n_a, generator=g)
    std[1, 4, 2] = 0.0
    floor = 0.01
    ref_mean, ref_std = _torch_update(samples, elites, mean, std, alpha, floor)

    if in_place:
        mean_out, std_out = mean, std
    else:
        mean_out, std_out = torch.full_like(mean, float("nan")), torch.full_like(std, float("nan"))
    cem.update_mean_std(
        wp.from_torch(samples),
        wp.from_torch(elites),
        wp.from_torch(mean),
        wp.from_torch(std),
        alpha,
        floor,
        wp.from_torch(mean_out),
        wp.from_torch(std_out),
    )
    scale = max(1.0, float(samples.abs().max()))
    torch.testing.assert_close(mean_out, ref_mean, rtol=0.0, atol=MEAN_TOL * scale)
    torch.testing.assert_close(std_out, ref_std, rtol=0.0, atol=STD_TOL * scale)
    assert float(std_out.min()) >= np.float32(floor)  # the floor as the kernel sees it, in fp32
    if alpha < 1.0:
        assert float(std_out[1, 4, 2]) == pytest.approx(floor)


def test_host_functions_reject_bad_arguments():
    returns = wp.zeros((2, 5), dtype=wp.float32, device=DEVICE)
    with pytest.raises(ValueError, match="elites_out"):
        cem.top_k_elites(returns, wp.zeros((2, 6), dtype=wp.int32, device=DEVICE))
    with pytest.raises(ValueError, match="elites_out"):
        cem.top_k_elites(returns, wp.zeros((2, 3), dtype=wp.int64, device=DEVICE))
    with pytest.raises(ValueError, match="best_out"):
        cem.argmax_returns(returns, wp.zeros(3, dtype=wp.int32, device=DEVICE))
    cp = wp.zeros((2, 5, 4, 3), dtype=wp.float32, device=DEVICE)
    bounds = wp.zeros(3, dtype=wp.float32, device=DEVICE)
    actions = wp.zeros((2, 5, 8, 3), dtype=wp.float32, device=DEVICE)
    with pytest.raises(ValueError, match="cp_dt"):
        cem.interpolate_control_points(cp, bounds, bounds, 0.0, 0.01, actions)
    with pytest.raises(ValueError, match="lo"):
        cem.interpolate_control_points(cp, wp.zeros(2, dtype=wp.float32, device=DEVICE), bounds, 0.02, 0.01, actions)
    ms = wp.zeros((2, 4, 3), dtype=wp.float32, device=DEVICE)
    elites = wp.zeros((2, 2), dtype=wp.int32, device=DEVICE)
    with pytest.raises(ValueError, match="alpha"):
        cem.update_mean_std(cp, elites, ms, ms, 1.5, 0.01, ms, ms)
    with pytest.raises(ValueError, match="std_floor"):
        cem.update_mean_std(cp, elites, ms, ms, 0.5, -1.0, ms, ms)
    with pytest.raises(ValueError, match="mean_out"):
        cem.update_mean_std(cp, elites, ms, ms, 0.5, 0.01, wp.zeros((2, 4, 2), dtype=wp.float32, device=DEVICE), ms)


@pytest.mark.parametrize("shift", [0.0, 0.2, 0.5, 1.0, 2.6, 30.0])
def test_shift_control_points_matches_interpolation_matrix(shift):
    from warpmb.planner import interpolation_matrix

    n_cp = 7
    cp = torch.randn(3, n_cp, 2, generator=torch.Generator().manual_seed(0))
    out = torch.zeros_like(cp)
    cem.shift_control_points(wp.from_torch(cp), shift, wp.from_torch(out))
    w = interpolation_matrix(np.arange(n_cp) + shift, 1.0, n_cp)
    torch.testing.assert_close(out, torch.einsum("dc,bca->bda", w, cp), rtol=0, atol=MEAN_TOL)
    with pytest.raises(ValueError, match="alias"):
        cem.shift_control_points(wp.from_torch(cp), shift, wp.from_torch(cp))


def test_sum_rewards_matches_torch():
    r = torch.randn(2, 5, 9, generator=torch.Generator().manual_seed(1))
    out = torch.zeros(2, 5)
    cem.sum_rewards(wp.from_torch(r), wp.from_torch(out))
    torch.testing.assert_close(out, r.sum(-1), rtol=0, atol=1e-5)


def test_sampler_rejects_bad_shapes():
    z = lambda *s: wp.zeros(s, dtype=wp.float32, device=DEVICE)  # noqa: E731
    seed = wp.zeros(1, dtype=wp.int32, device=DEVICE)
    with pytest.raises(ValueError, match="noise_map"):
        cem.sample_control_points(z(1, 4, 1), z(1, 4, 1), z(3, 3), seed, z(1), z(1), z(1, 2, 4, 1))
    with pytest.raises(ValueError, match="normals"):
        cem.sample_control_points(z(1, 4, 1), z(1, 4, 1), z(4, 4), seed, z(1), z(1), z(1, 2, 4, 1),
                                  normals=z(1, 2, 1, 3))
