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


# ------------------------------------------------------------------------------ the full planning step
# Kernels for a whole CEM planning step on the device (warpmb/planner_warp.py), all capturable in one
# CUDA graph: the seeds live in (1,) int32 device arrays and advance on the device.


@wp.kernel
def _sample_control_points(
    # In:
    mean_in: wp.array3d(dtype=float),
    std_in: wp.array3d(dtype=float),
    noise_map: wp.array2d(dtype=float),
    seed_in: wp.array(dtype=wp.int32),
    normals_in: wp.array4d(dtype=float),
    use_normals: int,
    lo_in: wp.array(dtype=float),
    hi_in: wp.array(dtype=float),
    include_mean: int,
    # Out:
    cp_out: wp.array4d(dtype=float),
):
    """Launch dim (B, P, n_cp, A); each thread draws the m normals of its (b, p, a) sequence again
    (counter-based, so every c sees the same z) and applies row c of the noise map."""
    b, p, c, a = wp.tid()
    mu = mean_in[b, c, a]
    x = mu
    if include_mean == 0 or p != 0:
        m = noise_map.shape[1]
        acc = float(0.0)
        if use_normals != 0:
            for j in range(m):
                acc += noise_map[c, j] * normals_in[b, p, a, j]
        else:
            seed = seed_in[0]
            base = ((b * cp_out.shape[1] + p) * cp_out.shape[3] + a) * m
            for j in range(m):
                state = wp.rand_init(seed, base + j)
                acc += noise_map[c, j] * wp.randn(state)
        x = mu + std_in[b, c, a] * acc
    cp_out[b, p, c, a] = wp.clamp(x, lo_in[a], hi_in[a])


@wp.kernel
def _advance_seed(seed: wp.array(dtype=wp.int32)):
    """Launch dim 1."""
    seed[0] = seed[0] + 1


@wp.kernel
def _penalize_disagreement(
    # In:
    member_returns: wp.array3d(dtype=float),
    lam: float,
    # In/out:
    returns: wp.array2d(dtype=float),
):
    """Launch dim (B, P): returns[b, p] -= lam * std_e member_returns[e, b, p] (population std)."""
    b, p = wp.tid()
    n_e = member_returns.shape[0]
    m = float(0.0)
    for e in range(n_e):
        m += member_returns[e, b, p]
    m = m / float(n_e)
    v = float(0.0)
    for e in range(n_e):
        d = member_returns[e, b, p] - m
        v += d * d
    returns[b, p] = returns[b, p] - lam * wp.sqrt(v / float(n_e))


@wp.kernel
def _mask_returns(
    # In:
    returns_in: wp.array2d(dtype=float),
    # Out:
    masked_out: wp.array2d(dtype=float),
    n_diverged: wp.array(dtype=wp.int32),
):
    """Launch dim (B, P): non-finite returns become -inf and are counted."""
    b, p = wp.tid()
    r = returns_in[b, p]
    if wp.isfinite(r):
        masked_out[b, p] = r
    else:
        masked_out[b, p] = -wp.inf
        wp.atomic_add(n_diverged, b, 1)


@wp.kernel
def _sum_rewards(
    # In:
    rewards_in: wp.array3d(dtype=float),
    # Out:
    returns_out: wp.array2d(dtype=float),
):
    """Launch dim (B, P)."""
    b, p = wp.tid()
    total = float(0.0)
    for t in range(rewards_in.shape[2]):
        total += rewards_in[b, p, t]
    returns_out[b, p] = total


@wp.kernel
def _plan_init(
    # In:
    plan_mean: wp.array3d(dtype=float),
    sigma: float,
    # Out:
    mean_out: wp.array3d(dtype=float),
    std_out: wp.array3d(dtype=float),
    best_cp: wp.array3d(dtype=float),
    best_ret: wp.array(dtype=float),
    best_rewards: wp.array2d(dtype=float),
    elite_ret: wp.array(dtype=float),
    n_diverged: wp.array(dtype=wp.int32),
):
    """Launch dim (B,): sampling distribution = (plan mean, sigma), no best yet."""
    b = wp.tid()
    for c in range(plan_mean.shape[1]):
        for a in range(plan_mean.shape[2]):
            v = plan_mean[b, c, a]
            mean_out[b, c, a] = v
            best_cp[b, c, a] = v
            std_out[b, c, a] = sigma
    for t in range(best_rewards.shape[1]):
        best_rewards[b, t] = wp.nan
    best_ret[b] = -wp.inf
    elite_ret[b] = -wp.inf
    n_diverged[b] = 0


@wp.kernel
def _track_best(
    # In:
    cp_in: wp.array4d(dtype=float),
    rewards_in: wp.array3d(dtype=float),
    masked_in: wp.array2d(dtype=float),
    elites_in: wp.array2d(dtype=wp.int32),
    # In / out:
    best_cp: wp.array3d(dtype=float),
    best_ret: wp.array(dtype=float),
    best_rewards: wp.array2d(dtype=float),
    # Out:
    elite_ret: wp.array(dtype=float),
):
    """Launch dim (B,): keep the best sequence over iterations (strictly better replaces) and the
    elites' mean return of this iteration."""
    b = wp.tid()
    k = elites_in.shape[1]
    total = float(0.0)
    for i in range(k):
        total += masked_in[b, elites_in[b, i]]
    elite_ret[b] = total / float(k)
    top = elites_in[b, 0]
    r = masked_in[b, top]
    if r > best_ret[b]:
        best_ret[b] = r
        for c in range(cp_in.shape[2]):
            for a in range(cp_in.shape[3]):
                best_cp[b, c, a] = cp_in[b, top, c, a]
        for t in range(rewards_in.shape[2]):
            best_rewards[b, t] = rewards_in[b, top, t]


@wp.kernel
def _select_plan(
    # In:
    best_cp: wp.array3d(dtype=float),
    best_ret: wp.array(dtype=float),
    mean_in: wp.array3d(dtype=float),
    elite_ret: wp.array(dtype=float),
    use_mean: int,
    # Out:
    plan_mean: wp.array3d(dtype=float),
    chosen_out: wp.array4d(dtype=float),
    expected_out: wp.array(dtype=float),
):
    """Launch dim (B, n_cp, A): the executed plan (best sample, or the elite mean) becomes the warm
    start; chosen_out is (B, 1, n_cp, A)."""
    b, c, a = wp.tid()
    v = best_cp[b, c, a]
    e = best_ret[b]
    if use_mean != 0:
        v = mean_in[b, c, a]
        e = elite_ret[b]
    plan_mean[b, c, a] = v
    chosen_out[b, 0, c, a] = v
    if c == 0 and a == 0:
        expected_out[b] = e


@wp.kernel
def _shift_points(
    # In:
    cp_in: wp.array3d(dtype=float),
    shift_cp: wp.float64,
    # Out:
    cp_out: wp.array3d(dtype=float),
):
    """Launch dim (B, n_cp, A): cp_out[b, d] = cp_in linearly interpolated at d + shift_cp, held at
    both ends (the weights of warpmb.planner.interpolation_matrix)."""
    b, d, a = wp.tid()
    n_cp = cp_in.shape[1]
    u = wp.clamp(wp.float64(d) + shift_cp, wp.float64(0.0), wp.float64(n_cp - 1))
    c = wp.min(int(wp.floor(u + wp.float64(1e-9))), n_cp - 1)
    w = float(0.0)
    if c < n_cp - 1:
        w = wp.clamp(float(u - wp.float64(c)), 0.0, 1.0)
    c1 = wp.min(c + 1, n_cp - 1)
    cp_out[b, d, a] = (1.0 - w) * cp_in[b, c, a] + w * cp_in[b, c1, a]


def sample_control_points(
    mean: wp.array,
    std: wp.array,
    noise_map: wp.array,
    seed: wp.array,
    lo: wp.array,
    hi: wp.array,
    cp_out: wp.array,
    *,
    include_mean: bool = False,
    normals: wp.array | None = None,
    placeholder: wp.array | None = None,
) -> None:
    """Colored-noise control points around (mean, std), clipped to [lo, hi], drawn on the device.

        cp_out[b, p, c, a] = clip(mean[b, c, a] + std[b, c, a] * sum_j M[c, j] z[b, p, a, j], lo[a], hi[a])
        z[b, p, a, j] = randn(rand_init(seed[0], ((b P + p) A + a) m + j))

    with M = noise_map (warpmb.colored_noise.colored_noise_matrix), so every (b, p, a) sequence over
    the control points is iCEM's colored noise. With include_mean, particle 0 is clip(mean).

    Args:
        mean, std: (B, n_cp, A) float32.
        noise_map: (n_cp, m) float32.
        seed: (1,) int32 device array (read in the kernel: change it in place between graph replays).
        lo, hi: (A,) float32 bounds.
        cp_out: (B, P, n_cp, A) float32.
        include_mean: particle 0 is the mean.
        normals: (B, P, A, m) float32 standard normals used instead of drawing them (tests,
            references).
        placeholder: a (1, 1, 1, 1) float32 stand-in for absent normals (to avoid an allocation per
            call, e.g. in a captured graph); allocated when None.
    """
    if cp_out.ndim != 4 or cp_out.dtype != wp.float32:
        raise ValueError(f"cp_out must be a float32 array of shape (B, P, n_cp, A), got {cp_out.dtype} {tuple(cp_out.shape)}")
    n_b, n_p, n_cp, n_a = cp_out.shape
    _check("mean", mean, (n_b, n_cp, n_a), wp.float32)
    _check("std", std, (n_b, n_cp, n_a), wp.float32)
    if noise_map.ndim != 2 or noise_map.shape[0] != n_cp or noise_map.shape[1] < 1:
        raise ValueError(f"noise_map must have shape ({n_cp}, m), got {tuple(noise_map.shape)}")
    _check("noise_map", noise_map, tuple(noise_map.shape), wp.float32)
    _check("seed", seed, (1,), wp.int32)
    _check("lo", lo, (n_a,), wp.float32)
    _check("hi", hi, (n_a,), wp.float32)
    if normals is not None:
        _check("normals", normals, (n_b, n_p, n_a, noise_map.shape[1]), wp.float32)
    elif placeholder is None:
        placeholder = wp.zeros((1, 1, 1, 1), dtype=wp.float32, device=cp_out.device)
    wp.launch(
        _sample_control_points,
        dim=(n_b, n_p, n_cp, n_a),
        inputs=[mean, std, noise_map, seed, normals if normals is not None else placeholder, int(normals is not None),
                lo, hi, int(bool(include_mean))],
        outputs=[cp_out],
        device=cp_out.device,
    )


def advance_seed(seed: wp.array) -> None:
    """seed[0] += 1 on the device (capturable)."""
    _check("seed", seed, (1,), wp.int32)
    wp.launch(_advance_seed, dim=1, inputs=[seed], device=seed.device)


def sum_rewards(rewards: wp.array, returns_out: wp.array) -> None:
    """returns_out[b, p] = sum_t rewards[b, p, t]; rewards (B, P, T), returns_out (B, P) float32."""
    if rewards.ndim != 3 or rewards.dtype != wp.float32:
        raise ValueError(f"rewards must be a float32 array of shape (B, P, T), got {rewards.dtype} {tuple(rewards.shape)}")
    _check("returns_out", returns_out, tuple(rewards.shape[:2]), wp.float32)
    wp.launch(_sum_rewards, dim=rewards.shape[:2], inputs=[rewards], outputs=[returns_out], device=rewards.device)


def mask_returns(returns: wp.array, masked_out: wp.array, n_diverged: wp.array) -> None:
    """masked_out = returns with every non-finite entry -inf; n_diverged[b] += their count.

    Args:
        returns, masked_out: (B, P) float32 (may be the same array).
        n_diverged: (B,) int32, accumulated (zero it first).
    """
    if returns.ndim != 2 or returns.dtype != wp.float32:
        raise ValueError(f"returns must be a float32 array of shape (B, P), got {returns.dtype} {tuple(returns.shape)}")
    _check("masked_out", masked_out, tuple(returns.shape), wp.float32)
    _check("n_diverged", n_diverged, (returns.shape[0],), wp.int32)
    wp.launch(_mask_returns, dim=returns.shape, inputs=[returns], outputs=[masked_out, n_diverged], device=returns.device)


def penalize_disagreement(member_returns: wp.array, lam: float, returns: wp.array) -> None:
    """returns[b, p] -= lam * std over e of member_returns[e, b, p], in place (capturable).

    Args:
        member_returns: (E, B, P) float32, each ensemble member's return of every sequence.
        lam: the penalty weight, finite and >= 0.
        returns: (B, P) float32, the members' mean returns; overwritten with the penalized ones.
    """
    if member_returns.ndim != 3 or member_returns.dtype != wp.float32:
        raise ValueError("member_returns must be a float32 array of shape (E, B, P), got "
                         f"{member_returns.dtype} {tuple(member_returns.shape)}")
    _check("returns", returns, tuple(member_returns.shape[1:]), wp.float32)
    if not (math.isfinite(lam) and lam >= 0):
        raise ValueError(f"lam={lam!r} must be finite and >= 0")
    wp.launch(_penalize_disagreement, dim=returns.shape, inputs=[member_returns, float(lam)], outputs=[returns],
              device=returns.device)


def shift_control_points(cp: wp.array, shift_cp: float, cp_out: wp.array) -> None:
    """cp_out[b, d] = cp linearly interpolated at d + shift_cp (in control-point intervals), held
    beyond both ends. cp, cp_out: (B, n_cp, A) float32, distinct arrays."""
    if cp.ndim != 3 or cp.dtype != wp.float32:
        raise ValueError(f"cp must be a float32 array of shape (B, n_cp, A), got {cp.dtype} {tuple(cp.shape)}")
    _check("cp_out", cp_out, tuple(cp.shape), wp.float32)
    if cp.ptr == cp_out.ptr:
        raise ValueError("cp_out must not alias cp")
    if not math.isfinite(shift_cp):
        raise ValueError(f"shift_cp must be finite, got {shift_cp!r}")
    wp.launch(_shift_points, dim=cp.shape, inputs=[cp, float(shift_cp)], outputs=[cp_out], device=cp.device)
