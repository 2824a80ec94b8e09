"""Pieces both paths of the fused rollout (kernels/rollout.py) share: the device functions that map a
member's slots to sequences, environments and output rows, the Gaussian head's counter-based noise and
the divergence rule; and the small kernels around either path (random mode's member draw, the noise
materialization for references, the reduction of step rewards to returns), each with its host function.

Shapes: E members, N sequences, T steps, obs_dim D; planes = E (fixed mode) or 1 (random mode).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .rewards import reward_of

wp.set_module_options({"enable_backward": False})


# ------------------------------------------------------------------------------ shared functions
@wp.func
def _slot_sequence(slot: int, table_value: int, count: int, random_mode: int) -> int:
    """Sequence index of a member's slot: the slot itself (fixed) or the table entry (random); -1 past count."""
    if slot >= count:
        return -1
    if random_mode != 0:
        return table_value
    return slot


@wp.func
def _row_sequence(lane_row: int, table_value: int, r0: int, count: int, random_mode: int) -> int:
    return _slot_sequence(r0 + lane_row, table_value, count, random_mode)


@wp.func
def _env_of(seq: int, n_particles: int) -> int:
    if seq < 0:
        return -1
    return seq // n_particles


@wp.func
def _plane_row(seq: int, plane: int, n_seq: int) -> int:
    """Row plane * N + seq of a (planes * N, ...) array, -1 for padding."""
    if seq < 0:
        return -1
    return plane * n_seq + seq


@wp.func
def _noise_key(seq: int, col: int, obs_dim: int) -> int:
    if seq < 0:
        return -1
    return seq * obs_dim + col


@wp.func
def _step_seed(seed: int, member: int, t: int, n_steps: int) -> int:
    """Per (member, step) seed of the noise; offsets are negative so they never meet the member draw's."""
    return wp.int32(wp.rand_init(seed, -1 - (member * n_steps + t)))


@wp.func
def _noise_of_key(key: int, step_seed: int) -> float:
    if key < 0:
        return 0.0
    state = wp.rand_init(step_seed, key)
    return wp.randn(state)


@wp.func
def _row_finite(obs: Any, row: int, obs_dim: int) -> bool:
    for j in range(obs_dim):
        if not wp.isfinite(obs[row, j]):
            return False
    return True


@wp.func
def _step_reward(task_id: int, obs: Any, act: Any, row: int, obs_dim: int) -> float:
    """Task reward of row ``row`` of arrays; NaN when the predicted observation has a non-finite entry."""
    if not _row_finite(obs, row, obs_dim):
        return wp.nan
    return reward_of(task_id, obs, act, row)


# ------------------------------------------------------------------------------ small kernels
@wp.kernel
def _assign_members(
    # In:
    seed_in: wp.array(dtype=wp.int32),
    n_members: int,
    # Out:
    members_out: wp.array(dtype=wp.int32),
    counts_out: wp.array(dtype=wp.int32),
    slots_out: wp.array2d(dtype=wp.int32),
):
    """Random mode: member of sequence n, appended to that member's slot list; launch dim (N,).

    counts_out must be zero before the launch. The order inside a slot list depends on the atomics,
    not the results: each row of a block is computed independently of the others.
    """
    n = wp.tid()
    state = wp.rand_init(seed_in[0], n)
    m = int(wp.randi(state, 0, n_members))
    members_out[n] = m
    k = wp.atomic_add(counts_out, m, 1)
    slots_out[m, k] = n


@wp.kernel
def _draw_noise(
    # In:
    seed_in: wp.array(dtype=wp.int32),
    n_steps: int,
    # Out:
    xi_out: wp.array4d(dtype=float),
):
    """xi_out[e, n, t, j], exactly the noise the rollout kernels draw; launch dim (E, N, T, D)."""
    e, n, t, j = wp.tid()
    d = xi_out.shape[3]
    xi_out[e, n, t, j] = _noise_of_key(n * d + j, _step_seed(seed_in[0], e, t, n_steps))


@wp.kernel
def _reduce_returns(
    # In:
    step_rewards_in: wp.array3d(dtype=float),
    write_members: int,
    write_rewards: int,
    # Out:
    returns_out: wp.array(dtype=float),
    member_returns_out: wp.array2d(dtype=float),
    rewards_out: wp.array2d(dtype=float),
):
    """Sum over steps, mean over planes (members); launch dim (N,). step_rewards_in: (planes, T, N)."""
    n = wp.tid()
    planes = step_rewards_in.shape[0]
    n_steps = step_rewards_in.shape[1]
    total = float(0.0)
    for e in range(planes):
        s = float(0.0)
        for t in range(n_steps):
            s += step_rewards_in[e, t, n]
        if write_members != 0:
            member_returns_out[e, n] = s
        total += s
    returns_out[n] = total / float(planes)
    if write_rewards != 0:
        for t in range(n_steps):
            acc = float(0.0)
            for e in range(planes):
                acc += step_rewards_in[e, t, n]
            rewards_out[n, t] = acc / float(planes)


# ------------------------------------------------------------------------------ host functions
@wp.kernel
def _cast_to_fp16(src: wp.array(dtype=float), dst: wp.array(dtype=wp.float16)):
    """dst[i] = src[i] rounded to fp16; launch dim (n,)."""
    i = wp.tid()
    dst[i] = wp.float16(src[i])


@wp.kernel
def _cast_to_bf16(src: wp.array(dtype=float), dst: wp.array(dtype=wp.bfloat16)):
    """dst[i] = src[i] rounded to bf16; launch dim (n,)."""
    i = wp.tid()
    dst[i] = wp.bfloat16(src[i])


@wp.kernel
def _pad_head(w: wp.array3d(dtype=Any), b: wp.array2d(dtype=float), w_out: wp.array3d(dtype=Any),
              b_out: wp.array2d(dtype=float)):
    """w_out[e, k, j] = w[e, k, j] and, for k == H, b_out[e, j] = b[e, j]; launch dim (E, H + 1, O)."""
    e, k, j = wp.tid()
    if k < w.shape[1]:
        w_out[e, k, j] = w[e, k, j]
    else:
        b_out[e, j] = b[e, j]


for _dtype in (wp.float32, wp.float16, wp.bfloat16):  # concrete overloads, compiled ahead of time with the module
    wp.overload(_pad_head, [wp.array3d(dtype=_dtype), wp.array2d(dtype=float), wp.array3d(dtype=_dtype),
                            wp.array2d(dtype=float)])


def pad_head(w: wp.array, b: wp.array, w_out: wp.array, b_out: wp.array, device) -> None:
    """Copy the head's weights w (E, H, O) and biases b (E, O) into the first O columns of w_out (E, H, O')
    and b_out (E, O'), O' >= O, whose other columns stay as they are (zero: RolloutWorkspace.head)."""
    e, h, o = w.shape
    wp.launch(_pad_head, dim=(e, h + 1, o), inputs=[w, b], outputs=[w_out, b_out], device=device)


def cast_weights(weights: tuple[wp.array, ...], low_out: tuple[wp.array, ...], device) -> None:
    """Round each float32 weight array into its fp16 or bf16 twin of the same shape (one launch per
    array): the low-precision rollouts read these, refreshed before every launch so that in-place
    training updates of the float32 parameters are seen."""
    for w, lo in zip(weights, low_out):
        kernel = _cast_to_fp16 if lo.dtype == wp.float16 else _cast_to_bf16
        wp.launch(kernel, dim=w.size, inputs=[w.flatten()], outputs=[lo.flatten()], device=device)


def assign_members(seed: wp.array, n_members: int, members_out: wp.array, counts_out: wp.array,
                   slots_out: wp.array, device) -> None:
    """Random mode: draw each sequence's member and fill the members' slot lists (a memset of
    counts_out, then one launch of N threads).

    Args:
        seed: (1,) int32.
        n_members: E.
        members_out: (N,) int32, the member of each sequence.
        counts_out: (E,) int32, slots per member (zeroed here first).
        slots_out: (E, N) int32, the sequences of each member's slots (the first counts_out[e] are set).
    """
    counts_out.zero_()
    wp.launch(_assign_members, dim=members_out.shape[0], inputs=[seed, n_members],
              outputs=[members_out, counts_out, slots_out], device=device)


def launch_draw_noise(seed: wp.array, xi_out: wp.array, device) -> None:
    """Write xi_out (E, N, T, D) float32 with the noise the rollout draws for the (1,) int32 seed."""
    wp.launch(_draw_noise, dim=xi_out.shape, inputs=[seed, xi_out.shape[2]], outputs=[xi_out], device=device)


def reduce_returns(step_rewards: wp.array, returns_out: wp.array, member_returns_out: wp.array | None,
                   rewards_out: wp.array | None, device) -> None:
    """Returns from the step rewards (one launch of N threads).

    Args:
        step_rewards: (planes, T, N) float32.
        returns_out: (N,) float32, the sum over steps averaged over planes.
        member_returns_out: (planes, N) float32, each plane's sum over steps, or None.
        rewards_out: (N, T) float32, the step rewards averaged over planes, or None.
    """
    wp.launch(
        _reduce_returns,
        dim=returns_out.shape[0],
        inputs=[step_rewards, int(member_returns_out is not None), int(rewards_out is not None)],
        outputs=[returns_out, member_returns_out, rewards_out],
        device=device,
    )
