"""Cross-entropy-method pieces in Warp, batched over environments.

Shapes: B environments, P particles (samples) per environment, n_cp control points, T planning
steps, A action dimensions, k elites. Every kernel works on all environments in one launch.

- interpolate_control_points: control points (B, P, n_cp, A) -> clipped actions (B, P, T, A).
- top_k_elites: returns (B, P) -> indices of the k largest, (B, k), in descending order.
- update_mean_std: elite mean and population std with momentum and a std floor, (B, n_cp, A).
- argmax_returns: returns (B, P) -> index of the largest, (B,).

NaN returns rank above every number, as in torch.topk and torch.argmax, so a diverging rollout is
picked and shows up downstream instead of being hidden.
"""

from __future__ import annotations

import math

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def _ranks_before(a: float, ia: int, b: float, ib: int) -> bool:
    """Whether (b, ib) comes before (a, ia) in descending order: larger first, NaN first of all,
    lower index first among equals."""
    a_nan = wp.isnan(a)
    b_nan = wp.isnan(b)
    if b_nan and not a_nan:
        return True
    if a_nan and not b_nan:
        return False
    if b_nan and a_nan:
        return ib < ia
    if b > a:
        return True
    if b == a:
        return ib < ia
    return False


@wp.kernel
def _interpolate(
    # In:
    cp_in: wp.array4d(dtype=float),
    lo_in: wp.array(dtype=float),
    hi_in: wp.array(dtype=float),
    step_per_cp: wp.float64,
    # Out:
    actions_out: wp.array4d(dtype=float),
):
    """Launch dim (B, P, T); loops over A."""
    b, p, t = wp.tid()
    n_cp = cp_in.shape[2]
    # Position of step t in control-point intervals, in float64 so that step times far along a long
    # horizon keep full fp32 accuracy in the weight w (one multiply per thread).
    s = wp.float64(t) * step_per_cp
    c = int(wp.floor(s))
    w = float(0.0)
    if c >= n_cp - 1:  # at or beyond the last control point: hold it
        c = n_cp - 1
    else:
        w = float(s - wp.float64(c))
    c1 = wp.min(c + 1, n_cp - 1)
    for a in range(cp_in.shape[3]):
        v = (1.0 - w) * cp_in[b, p, c, a] + w * cp_in[b, p, c1, a]
        actions_out[b, p, t, a] = wp.clamp(v, lo_in[a], hi_in[a])


@wp.kernel
def _top_k(
    # In:
    returns_in: wp.array2d(dtype=float),
    # Out:
    elites_out: wp.array2d(dtype=wp.int32),
):
    """Rank by counting; launch dim (B, P). Writes particle p to slot rank(p) when rank(p) < k."""
    b, p = wp.tid()
    r = returns_in[b, p]
    rank = int(0)
    for q in range(returns_in.shape[1]):
        if _ranks_before(r, p, returns_in[b, q], q):
            rank += 1
    if rank < elites_out.shape[1]:
        elites_out[b, rank] = p


@wp.kernel
def _update_mean_std(
    # In:
    samples_in: wp.array4d(dtype=float),
    elites_in: wp.array2d(dtype=wp.int32),
    mean_in: wp.array3d(dtype=float),
    std_in: wp.array3d(dtype=float),
    alpha: float,
    std_floor: float,
    # Out:
    mean_out: wp.array3d(dtype=float),
    std_out: wp.array3d(dtype=float),
):
    """Launch dim (B, n_cp, A); two passes over the k elites."""
    b, c, a = wp.tid()
    k = elites_in.shape[1]
    total = float(0.0)
    for i in range(k):
        total += samples_in[b, elites_in[b, i], c, a]
    elite_mean = total / float(k)
    sq = float(0.0)
    for i in range(k):
        d = samples_in[b, elites_in[b, i], c, a] - elite_mean
        sq += d * d
    elite_std = wp.sqrt(sq / float(k))  # population std (unbiased=False)
    old_mean = mean_in[b, c, a]
    old_std = std_in[b, c, a]
    mean_out[b, c, a] = alpha * old_mean + (1.0 - alpha) * elite_mean
    std_out[b, c, a] = wp.max(alpha * old_std + (1.0 - alpha) * elite_std, std_floor)


@wp.kernel
def _argmax(
    # In:
    returns_in: wp.array2d(dtype=float),
    # Out:
    best_out: wp.array(dtype=wp.int32),
):
    """Launch dim (B,); first index among equal maxima."""
    b = wp.tid()
    best = int(0)
    best_r = returns_in[b, 0]
    for q in range(1, returns_in.shape[1]):
        r = returns_in[b, q]
        if _ranks_before(best_r, best, r, q):
            best = q
            best_r = r
    best_out[b] = best


def _check(name: str, arr: wp.array, shape: tuple[int, ...], dtype) -> None:
    if tuple(arr.shape) != tuple(shape) or arr.dtype != dtype:
        raise ValueError(
            f"{name} must be a {wp.types.type_repr(dtype)} array of shape {tuple(shape)}, "
            f"got {wp.types.type_repr(arr.dtype)} {tuple(arr.shape)}"
        )


def interpolate_control_points(
    cp: wp.array,
    lo: wp.array,
    hi: wp.array,
    cp_dt: float,
    plan_dt: float,
    actions_out: wp.array,
) -> None:
    """Piecewise-linear actions from control points, clipped to [lo, hi].

    Control point c sits at time c * cp_dt, step t at time t * plan_dt; the action of step t is the
    linear interpolation of its two neighbouring control points, and the last control point is held
    beyond the end.

    Args:
        cp: (B, P, n_cp, A) control points.
        lo, hi: (A,) action bounds, lo <= hi.
        cp_dt: control-point spacing [s], > 0.
        plan_dt: planning step [s], > 0.
        actions_out: (B, P, T, A) written with the actions of steps 0 .. T - 1.
    """
    if not (math.isfinite(cp_dt) and cp_dt > 0):
        raise ValueError(f"cp_dt must be a finite float > 0, got {cp_dt!r}")
    if not (math.isfinite(plan_dt) and plan_dt > 0):
        raise ValueError(f"plan_dt must be a finite float > 0, got {plan_dt!r}")
    if cp.ndim != 4 or cp.dtype != wp.float32:
        raise ValueError(f"cp must be a float32 array of shape (B, P, n_cp, A), got {cp.dtype} {tuple(cp.shape)}")
    n_b, n_p, _, n_a = cp.shape
    _check("lo", lo, (n_a,), wp.float32)
    _check("hi", hi, (n_a,), wp.float32)
    if actions_out.ndim != 4:
        raise ValueError(f"actions_out must have shape ({n_b}, {n_p}, T, {n_a}), got {tuple(actions_out.shape)}")
    _check("actions_out", actions_out, (n_b, n_p, actions_out.shape[2], n_a), wp.float32)
    wp.launch(
        _interpolate,
        dim=(n_b, n_p, actions_out.shape[2]),
        inputs=[cp, lo, hi, plan_dt / cp_dt],
        outputs=[actions_out],
        device=cp.device,
    )


def top_k_elites(returns: wp.array, elites_out: wp.array) -> None:
    """Indices of the k largest returns per environment, largest first (the set of torch.topk).

    Args:
        returns: (B, P) float32 returns.
        elites_out: (B, k) int32, 1 <= k <= P, written with particle indices.
    """
    if returns.ndim != 2 or returns.dtype != wp.float32:
        raise ValueError(f"returns must be a float32 array of shape (B, P), got {returns.dtype} {tuple(returns.shape)}")
    n_b, n_p = returns.shape
    if elites_out.ndim != 2 or not 1 <= elites_out.shape[1] <= n_p:
        raise ValueError(f"elites_out must have shape ({n_b}, k) with k in [1, {n_p}], got {tuple(elites_out.shape)}")
    _check("elites_out", elites_out, (n_b, elites_out.shape[1]), wp.int32)
    wp.launch(_top_k, dim=(n_b, n_p), inputs=[returns], outputs=[elites_out], device=returns.device)


def update_mean_std(
    samples: wp.array,
    elites: wp.array,
    mean: wp.array,
    std: wp.array,
    alpha: float,
    std_floor: float,
    mean_out: wp.array,
    std_out: wp.array,
) -> None:
    """Momentum update of the sampling distribution from the elites.

        mean_out = alpha * mean + (1 - alpha) * elite_mean
        std_out  = max(alpha * std + (1 - alpha) * elite_std, std_floor)

    with elite_std the population standard deviation (unbiased=False) over the k elites.

    Args:
        samples: (B, P, n_cp, A) sampled control points.
        elites: (B, k) int32 particle indices in [0, P).
        mean, std: (B, n_cp, A) current distribution.
        alpha: momentum, in [0, 1].
        std_floor: lower bound of the new std, >= 0.
        mean_out, std_out: (B, n_cp, A) written with the new distribution; may be mean and std
            themselves (each thread reads and writes one element).
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    if not (math.isfinite(std_floor) and std_floor >= 0.0):
        raise ValueError(f"std_floor must be a finite float >= 0, got {std_floor!r}")
    if samples.ndim != 4 or samples.dtype != wp.float32:
        raise ValueError(
            f"samples must be a float32 array of shape (B, P, n_cp, A), got {samples.dtype} {tuple(samples.shape)}"
        )
    n_b, _, n_cp, n_a = samples.shape
    if elites.ndim != 2 or elites.shape[1] < 1:
        raise ValueError(f"elites must have shape ({n_b}, k) with k >= 1, got {tuple(elites.shape)}")
    _check("elites", elites, (n_b, elites.shape[1]), wp.int32)
    for name, arr in (("mean", mean), ("std", std), ("mean_out", mean_out), ("std_out", std_out)):
        _check(name, arr, (n_b, n_cp, n_a), wp.float32)
    wp.launch(
        _update_mean_std,
        dim=(n_b, n_cp, n_a),
        inputs=[samples, elites, mean, std, float(alpha), float(std_floor)],
        outputs=[mean_out, std_out],
        device=samples.device,
    )


def argmax_returns(returns: wp.array, best_out: wp.array) -> None:
    """Index of the largest return per environment (first among equals, NaN counts as largest).

    Args:
        returns: (B, P) float32 returns, P >= 1.
        best_out: (B,) int32, written with particle indices.
    """
    if returns.ndim != 2 or returns.dtype != wp.float32 or returns.shape[1] < 1:
        raise ValueError(f"returns must be a float32 array of shape (B, P), got {returns.dtype} {tuple(returns.shape)}")
    _check("best_out", best_out, (returns.shape[0],), wp.int32)
    wp.launch(_argmax, dim=returns.shape[0], inputs=[returns], outputs=[best_out], device=returns.device)
