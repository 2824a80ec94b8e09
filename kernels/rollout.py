"""Fused learned-model rollout: every action sequence over the whole horizon, rewards included.

From B start observations and B x P action sequences of T steps, each sequence is rolled out with
the ensemble warpmb.ensemble.EnsembleMLP and scored with the task's reward (kernels/rewards.py) on
the predicted observations:

    x_0 = start[b],   x_{t+1} = x_t + dt f_e(x_t, u_t)                          deterministic head
                      x_{t+1} = x_t + dt (mu_e(x_t, u_t) + sigma_e(x_t, u_t) xi_t)  Gaussian head
    r_t = task.reward(x_{t+1}, u_t),   return = sum_t r_t

Member modes (the paper holds one member fixed for the whole horizon):
- "fixed": every sequence with every member (E x B x P rollouts); returns are the member mean.
- "random": one member per sequence, m(n) = randi(rand_init(seed, n)) mod E, drawn on the device
  (the draw is written to members_out).

Noise of the Gaussian head: given (xi, tests) or drawn in the kernel as
    xi[e, n, t, j] = randn(rand_init(int32(rand_init(seed, -1 - (e T + t))), n D + j))
with seed read from a (1,) int32 device array (change it in place between replays of a captured
graph). draw_noise() materializes exactly these values, so a reference can use the same noise.

Divergence: a step whose predicted observation has a non-finite entry gets reward NaN (whatever the
task's reward would make of it), so NaN reaches the return and the planner can count the sequence as
diverged; nothing is replaced.

Two paths compute the same thing:
- tiled (fast): one tiled launch for all T steps. Block (e, k) owns `rows` slots of member e and keeps
  their state in shared memory for the whole horizon; every step streams the member's weights through
  one (chunk, H) shared tile, and one lane per row scores the reward. One compiled module per
  (task reward function, obs_dim, act_dim, width, depth, head, rows, chunk, matmul precision, register
  cap, weight staging rows) and block_dim -- one per
  paper network; the task's reward is compiled in because tile indices are bounds-checked at compile
  time, and walker stand/walk/run share one module (the move speed is a run-time argument), as do
  the activation, dt, std bounds, E, B, P, T, member mode and noise source. check_rollout_tiled
  raises ValueError before compiling or launching when the block's shared memory does not fit.
- fallback (any size): per step, the per-layer kernels of kernels/ensemble_mlp.py plus an input and a
  reward kernel; one shared compiled module for every network shape.
Both end with one reduce launch (returns, member returns, member-mean rewards). Random mode adds one
memset and one assignment launch before them.

Shapes: E members, B environments, P particles, N = B P sequences, T steps, obs_dim D, act_dim A.
Launches go to the current Warp stream of params.device; on CUDA, wrap calls in
wp.ScopedStream(wp.stream_from_torch()) so they order with torch's work on the same tensors.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import warp as wp

from .ensemble_mlp import (
    EnsembleMLPParams,
    _activate,
    _det_update,
    _gauss_update,
    _normalize,
    _round_up,
    _tile_bytes,
    allocate_scratch,
    ensemble_step,
    shared_limit_bytes,
)
from .rewards import check_task_arrays, clamp_unit, reward_of, task_reward_func

wp.set_module_options({"enable_backward": False})

PRECISIONS: tuple[str, ...] = ("fp32", "tf32")
"""Matmul precisions of the tiled path (TileConfig.precision)."""

MEMBER_MODES: tuple[str, ...] = ("fixed", "random")
"""How sequences meet members: every member for every sequence, or one seeded member per sequence."""

PATHS: tuple[str, ...] = ("auto", "tiled", "fallback")
"""Which path ensemble_rollout takes: "auto" = tiled when check_rollout_tiled passes, else fallback."""


@dataclasses.dataclass(frozen=True)
class TileConfig:
    """Compile-time tile sizes of the tiled path (each distinct value compiles a new module).

    Attributes:
        rows: slots (sequences of one member) per block; state tiles are (rows, D).
        chunk: weight rows streamed through shared memory per matmul; must divide the hidden width.
        block_dim: threads per block on CUDA (Warp runs 1 per block on the CPU unless
            wp.config.enable_cpu_blocks is set).
        precision: "fp32", or "tf32": the matmuls take TF32 inputs with fp32 accumulation (tensor
            cores; Warp's cuBLASDx GEMM on compute capability >= 8.0, elsewhere fp32 with a warning
            at compile time). Storage, activations, the Euler step and the rewards stay fp32.
    """

    rows: int = 16
    chunk: int = 16
    block_dim: int = 128
    precision: str = "fp32"

    def __post_init__(self) -> None:
        for name in ("rows", "chunk", "block_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TileConfig.{name} must be an int >= 1, got {value!r}")
        if self.block_dim > 1024:
            raise ValueError(f"TileConfig.block_dim must be <= 1024, got {self.block_dim}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TileConfig.precision {self.precision!r} is not known; allowed: {', '.join(PRECISIONS)}")

    @classmethod
    def parse(cls, text: str) -> "TileConfig":
        """``"rows,chunk,block_dim[,precision]"`` (e.g. ``"16,32,128"``, ``"8,32,128,tf32"``) ->
        TileConfig; ValueError names the text."""
        parts = text.replace("x", ",").replace("-", ",").split(",")
        precision = parts.pop() if len(parts) == 4 else "fp32"
        try:
            rows, chunk, block_dim = (int(x) for x in parts)
        except ValueError:
            raise ValueError(f"tiling {text!r} must be three integers rows,chunk,block_dim and an optional "
                             f"precision ({', '.join(PRECISIONS)}), e.g. 16,32,128 or 8,32,128,tf32") from None
        try:
            return cls(rows, chunk, block_dim, precision)
        except ValueError as e:
            raise ValueError(f"tiling {text!r}: {e}") from None

    def __str__(self) -> str:
        return f"{self.rows}x{self.chunk}x{self.block_dim}" + ("" if self.precision == "fp32" else f"-{self.precision}")


AUTO_ROWS: tuple[int, ...] = (64, 32, 16, 8)
"""Rows per block that auto_tiling chooses from, largest first."""


def auto_tiling(params: EnsembleMLPParams, seqs_per_member: int, precision: str = "fp32") -> TileConfig:
    """Tile sizes for a rollout of ``seqs_per_member`` sequences per ensemble member, with matmuls in
    ``precision`` (TileConfig.precision; it does not change the choice).

    On CUDA: the largest rows of AUTO_ROWS whose E * ceil(seqs / rows) blocks still cover every SM and
    whose block fits the shared memory (chunk 32, or 16 where 32 does not divide the width;
    block_dim 256); when no choice covers the SMs, the smallest that fits. Few sequences (latency)
    thus get many small blocks, many sequences (throughput) large blocks that reuse each streamed
    weight chunk for more rows. Measured on an H100 (2026-12-13, bench): cartpole B = 1 8x32x128
    1.77 ms against 16x16x128 2.08 ms; B = 64 64x32x256 26.0 against 35.3 ms; walker B = 64 73.7
    against 104.6 ms. On an H200 (2026-12-16, scalar GEMM): B = 1 8x32x256 against 8x32x128 walker
    3.22 against 4.08 ms, cartpole 1.46 against 1.86; 16 warps, 8x32x512, gave walker 3.05 but cartpole
    1.77. (ncu of cuBLASDx's 8x32x128: one 4-warp block per SM issued an instruction every 3.8 cycles,
    stalled on dependent instructions, which more warps hide.) On the CPU (one lane per block):
    TileConfig().
    """
    device = wp.get_device(params.device)
    if not device.is_cuda:
        return TileConfig(precision=precision)
    return dataclasses.replace(pick_tiling(params, seqs_per_member, device.sm_count), precision=precision)


def pick_tiling(params: EnsembleMLPParams, seqs_per_member: int, n_sm: int, limit_bytes: int | None = None) -> TileConfig:
    """auto_tiling's rule for a device of ``n_sm`` SMs and ``limit_bytes`` of shared memory per block
    (default: params.device's)."""
    width = params.hidden_widths[0]
    chunk = 32 if width % 32 == 0 else 16
    fitting = []
    for rows in AUTO_ROWS:
        tiling = TileConfig(rows, chunk, 256)
        try:
            check_rollout_tiled(params, tiling, limit_bytes)
        except ValueError:
            continue
        fitting.append(tiling)
        if params.ensemble_size * -(-seqs_per_member // rows) >= n_sm:
            return tiling
    return fitting[-1] if fitting else TileConfig()


def input_chunk(chunk: int) -> int:
    """Weight rows per streamed chunk of the input layer: at most 16, so the input (obs + act, often
    under 32 wide) is padded little while the hidden layers stream in larger chunks."""
    return min(chunk, 16)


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


@wp.kernel
def _fallback_inputs(
    # In:
    start_in: wp.array2d(dtype=float),
    actions_in: wp.array2d(dtype=float),
    slots_in: wp.array2d(dtype=wp.int32),
    counts_in: wp.array(dtype=wp.int32),
    xi_in: wp.array2d(dtype=float),
    seed_in: wp.array(dtype=wp.int32),
    n_particles: int,
    t: int,
    n_steps: int,
    random_mode: int,
    noise: int,  # 0: none (deterministic head), 1: drawn, 2: from xi_in
    # Out:
    obs_out: wp.array3d(dtype=float),
    act_out: wp.array3d(dtype=float),
    xi_out: wp.array3d(dtype=float),
):
    """Per-step inputs of slot s of member e; launch dim (E, S). obs_out is written at t == 0 only."""
    e, s = wp.tid()
    table_value = int(-1)
    if random_mode != 0:
        table_value = slots_in[e, s]
    seq = _slot_sequence(s, table_value, counts_in[e], random_mode)
    n_seq = actions_in.shape[0]
    d = obs_out.shape[2]
    a = act_out.shape[2]
    if t == 0:
        b = _env_of(seq, n_particles)
        for j in range(d):
            v = float(0.0)
            if b >= 0:
                v = start_in[b, j]
            obs_out[e, s, j] = v
    for j in range(a):
        v = float(0.0)
        if seq >= 0:
            v = actions_in[seq, t * a + j]
        act_out[e, s, j] = v
    if noise == 1:
        step_seed = _step_seed(seed_in[0], e, t, n_steps)
        for j in range(d):
            xi_out[e, s, j] = _noise_of_key(_noise_key(seq, j, d), step_seed)
    elif noise == 2:
        for j in range(d):
            v = float(0.0)
            if seq >= 0:
                v = xi_in[e * n_seq + seq, t * d + j]
            xi_out[e, s, j] = v


@wp.kernel
def _fallback_reward(
    # In:
    obs_in: wp.array3d(dtype=float),
    act_in: wp.array3d(dtype=float),
    slots_in: wp.array2d(dtype=wp.int32),
    counts_in: wp.array(dtype=wp.int32),
    task_id: int,
    t: int,
    random_mode: int,
    write_obs: int,
    # Out:
    step_rewards_out: wp.array3d(dtype=float),
    obs_out: wp.array2d(dtype=float),
):
    """Reward (and observation) of step t for slot s of member e; launch dim (E, S)."""
    e, s = wp.tid()
    table_value = int(-1)
    if random_mode != 0:
        table_value = slots_in[e, s]
    seq = _slot_sequence(s, table_value, counts_in[e], random_mode)
    if seq < 0:
        return
    plane = e
    if random_mode != 0:
        plane = 0
    d = obs_in.shape[2]
    step_rewards_out[plane, t, seq] = _step_reward(task_id, obs_in[e], act_in[e], s, d)
    if write_obs != 0:
        row = _plane_row(seq, plane, step_rewards_out.shape[2])
        for j in range(d):
            obs_out[row, t * d + j] = obs_in[e, s, j]


# ------------------------------------------------------------------------------ tiled kernel
_FUSED_KERNELS: dict[tuple, wp.Kernel] = {}


def _int_from_env(name: str, default: int, low: int, high: int | None, allowed: str) -> int:
    """The integer in environment variable ``name`` (``default`` when unset); ValueError naming the text
    and ``allowed`` when it is no integer in [low, high] (high None: no upper bound)."""
    text = os.environ.get(name, str(default))
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < low or (high is not None and value > high):
        raise ValueError(f"{name}={text!r} is not allowed; use {allowed}")
    return value


def _stage_rows_from_env() -> int:
    return _int_from_env("WARPMB_STAGE_ROWS", 8, 0, None, "0 (whole chunks) or a row count >= 1")


STAGE_ROWS: int = _stage_rows_from_env()
"""Weight rows per register tile on the way from global to shared memory (``WARPMB_STAGE_ROWS``; 0:
the whole chunk at once, as before 2026-12-16). A weight slice reaches shared memory through a register
tile (tile_load, then tile_assign); a (32 x 256) slice on 128 threads is 64 floats per thread in a kernel
that uses all 255 registers. Spills per thread in the sm_90 cubins, whole chunk -> 8 rows (shared memory
unchanged; 2026-12-16): walker det 8x32x128 880 -> 0 bytes, 64x32x256 1016 -> 560; walker stoch 8x32x128
2720 -> 272; finger det 16x32x128 2368 -> 464."""


GEMMS: tuple[str, ...] = ("auto", "scalar", "mathdx")
"""How the tiled path's matmuls run on CUDA (``WARPMB_GEMM``): "scalar", Warp's register-blocked scalar
GEMM (module option ``enable_mathdx_gemm=False``; what the CPU always runs; an sm_90 variant compiled in
2-7 s on the 2-core development CPU against 8-38 s with cuBLASDx),
"mathdx", Warp's cuBLASDx GEMM (LTO; the only one with TF32), or "auto" (the default): scalar for fp32,
cuBLASDx for TF32 (gemm_for). Measured on an H200 (2026-12-16, bench, auto tiling, fp32): scalar against
cuBLASDx walker B = 1/16/64 4.28/16.62/64.61 ms against 4.67/19.09/74.50, cartpole 1.95/6.28/24.53
against 1.94/6.85/26.12: cuBLASDx reads and writes the whole (rows x H) accumulator in shared memory
for every (rows x chunk)(chunk x H) product."""


def _gemm_from_env() -> str:
    text = os.environ.get("WARPMB_GEMM", "auto")
    if text not in GEMMS:
        raise ValueError(f"WARPMB_GEMM={text!r} is not allowed; use one of {', '.join(GEMMS)}")
    return text


GEMM: str = _gemm_from_env()


def gemm_for(precision: str) -> str:
    """The GEMM ("scalar" or "mathdx") the tiled rollout uses at ``precision`` under GEMM; ValueError for
    TF32 with the scalar GEMM (it would compute in fp32)."""
    if GEMM == "auto":
        return "mathdx" if precision == "tf32" else "scalar"
    if precision == "tf32" and GEMM != "mathdx":
        raise ValueError(f"precision 'tf32' needs WARPMB_GEMM=mathdx or auto (the scalar GEMM computes in fp32), "
                         f"got {GEMM!r}")
    return GEMM


def stage_rows_for(stage: int, chunk: int) -> int:
    """Rows per staging tile of a ``chunk``-row weight slice: the largest divisor of chunk <= stage
    (stage 0: the whole chunk)."""
    if stage <= 0 or stage >= chunk:
        return chunk
    return max(r for r in range(1, stage + 1) if chunk % r == 0)


SM_REGISTERS = 65536
"""32-bit registers per SM (compute capability 7.0 to 9.0): a block of block_dim threads launches only if
block_dim x registers per thread fits."""


def _min_blocks_from_env() -> int:
    return _int_from_env("WARPMB_MIN_BLOCKS", 1, 1, 32, "a block count per SM from 1 to 32")


MIN_BLOCKS: int = _min_blocks_from_env()
"""Blocks of the tiled rollout that the register cap leaves room for on one SM (``WARPMB_MIN_BLOCKS``,
default 1; auto_tiling does not look at it). Registers are one of the two limits of B = 64's one 8-warp
block per SM (ncu, H200, 2026-12-16; shared memory the other, which already allows only one 64-row
block): 2 with 32-row blocks (about 110 KB of shared memory for walker) gives the compiler 128 registers
per thread, two blocks per SM, and more spills."""


SM_WARPS = 64
"""Resident warps per SM (compute capability 8.0 and 9.0)."""


def register_cap(block_dim: int, min_blocks: int | None = None) -> int | None:
    """Registers per thread for the tiled rollout's blocks of ``block_dim`` threads, ``min_blocks``
    (default MIN_BLOCKS) of them per SM (None: the compiler's own limit, 255). The fused kernel with
    cuBLASDx used all 255 (sm_90 cubins, 2026-12-16), so a block of more than 256 threads would not
    launch without a cap. Registers go to whole warps, 8 per thread at a time: 288 threads (9 warps)
    get 224, 384 get 168, 512 get 128, two blocks of 256 get 128. ValueError when the blocks exceed an
    SM's SM_WARPS warps."""
    blocks = MIN_BLOCKS if min_blocks is None else min_blocks
    warps = -(-block_dim // 32) * blocks
    if warps > SM_WARPS:
        raise ValueError(f"{blocks} block(s) of {block_dim} threads per SM (WARPMB_MIN_BLOCKS) are {warps} warps; "
                         f"an SM holds {SM_WARPS}")
    cap = SM_REGISTERS // (32 * warps) // 8 * 8
    return None if cap >= 255 else cap


def _fused_kernel(
    reward_fn: wp.Function, d: int, a: int, h: int, depth: int, gaussian: bool, rows: int, chunk: int,
    precision: str = "fp32", max_registers: int | None = None,
) -> wp.Kernel:
    """The tiled rollout kernel of one network shape, task reward, tiling and matmul precision, with
    ``max_registers`` per thread (register_cap; None: no cap), staging weights STAGE_ROWS rows at a time
    (stage_rows_for makes it divide each chunk), matmuls by gemm_for(precision) (WARPMB_GEMM).

    Every matmul site calls ``wp.tile_matmul`` itself. A generic ``@wp.func`` wrapper (as before
    2026-12-16) compiles to one C++ template whose cuBLASDx GEMM Warp generates for the first call's
    shapes only: every layer then ran the input layer's GEMM, and the head's wrote past its tile (the
    illegal memory access of the TF32 rollout on the H100; the CPU's scalar GEMM hid it).
    tests/test_aot.py checks the CUDA source for one GEMM per shape.
    """
    in_chunk = input_chunk(chunk)
    sub_h = stage_rows_for(STAGE_ROWS, chunk)  # rows per staging tile of the (chunk x h) weight slices
    sub_in = stage_rows_for(STAGE_ROWS, in_chunk)  # and of the input layer's (in_chunk x h) ones
    gemm = gemm_for(precision)
    key = (reward_fn.key, d, a, h, depth, gaussian, rows, chunk, precision, max_registers, sub_h, sub_in)
    if key in _FUSED_KERNELS:
        return _with_gemm(_FUSED_KERNELS[key], gemm)
    tf32 = precision == "tf32"  # a bool: Warp hashes no str constants
    in_pad = _round_up(d + a, in_chunk)
    out = 2 * d if gaussian else d

    @wp.kernel(enable_backward=False, module="unique", cuda_max_registers=max_registers)
    def _fused_rollout(
        # In:
        start_in: wp.array2d(dtype=float),
        actions_in: wp.array2d(dtype=float),
        slots_in: wp.array2d(dtype=wp.int32),
        counts_in: wp.array(dtype=wp.int32),
        xi_in: wp.array2d(dtype=float),
        seed_in: wp.array(dtype=wp.int32),
        in_mean_in: wp.array(dtype=float),
        in_std_in: wp.array(dtype=float),
        w0_in: wp.array3d(dtype=float),
        b0_in: wp.array2d(dtype=float),
        w1_in: wp.array3d(dtype=float),
        b1_in: wp.array2d(dtype=float),
        w2_in: wp.array3d(dtype=float),
        b2_in: wp.array2d(dtype=float),
        w3_in: wp.array3d(dtype=float),
        b3_in: wp.array2d(dtype=float),
        w_head_in: wp.array3d(dtype=float),
        b_head_in: wp.array2d(dtype=float),
        out_mean_in: wp.array(dtype=float),
        out_std_in: wp.array(dtype=float),
        n_particles: int,
        n_steps: int,
        random_mode: int,
        draw_noise: int,
        write_obs: int,
        task_param: float,
        activation: int,
        consts: wp.vec3,  # (dt, s_min, s_max)
        n_in_chunks: int,  # run-time loop counts keep Warp from unrolling (and duplicating) tiles
        n_h_chunks: int,
        # Out:
        step_rewards_out: wp.array3d(dtype=float),
        obs_out: wp.array2d(dtype=float),
    ):
        """Launch dim (E, ceil(S / rows)), tiled; the whole horizon in one launch.

        start_in (B, D); actions_in (N, T A); slots_in (E, S) slot table (random mode); counts_in (E,)
        slots per member; xi_in (E N, T D) given noise (draw_noise == 0); step_rewards_out
        (planes, T, N); obs_out (planes N, T D) when write_obs. w2/w3 are read only when depth >= 3/4.
        """
        e, blk, lane = wp.tid()
        r0 = blk * rows
        count = counts_in[e]
        if r0 >= count:  # block-uniform: the whole block leaves
            return
        n_seq = actions_in.shape[0]
        plane = e
        if random_mode != 0:
            plane = 0

        # Row bookkeeping: sequence of each row (-1 = padding), its environment and output rows.
        table = wp.tile_load(slots_in[e], shape=rows, offset=r0)  # reads 0 past the end
        seq = wp.tile_zeros(shape=rows, dtype=int, storage="shared")
        wp.tile_assign(seq, wp.tile_map(_row_sequence, wp.tile_arange(rows, dtype=int), table, r0, count, random_mode))
        env = wp.tile_zeros(shape=rows, dtype=int, storage="shared")
        wp.tile_assign(env, wp.tile_map(_env_of, seq, n_particles))
        out_row = wp.tile_zeros(shape=rows, dtype=int, storage="shared")
        wp.tile_assign(out_row, wp.tile_map(_plane_row, seq, plane, n_seq))

        # State, inputs and constants that live for the whole horizon.
        obs = wp.tile_zeros(shape=(rows, d), dtype=float, storage="shared")
        wp.tile_assign(obs, wp.tile_load_indexed(start_in, indices=env, shape=(rows, d), axis=0))
        act = wp.tile_zeros(shape=(rows, a), dtype=float, storage="shared")
        x = wp.tile_zeros(shape=(rows, in_pad), dtype=float, storage="shared")  # zero padding stays 0
        m_obs = wp.tile_broadcast(wp.tile_load(in_mean_in, shape=d, offset=0), shape=(rows, d))
        s_obs = wp.tile_broadcast(wp.tile_load(in_std_in, shape=d, offset=0), shape=(rows, d))
        m_act = wp.tile_broadcast(wp.tile_load(in_mean_in, shape=a, offset=d), shape=(rows, a))
        s_act = wp.tile_broadcast(wp.tile_load(in_std_in, shape=a, offset=d), shape=(rows, a))
        o_mean = wp.tile_broadcast(wp.tile_load(out_mean_in, shape=d), shape=(rows, d))
        o_std = wp.tile_broadcast(wp.tile_load(out_std_in, shape=d), shape=(rows, d))
        bias0 = wp.tile_broadcast(wp.tile_load(b0_in[e], shape=h), shape=(rows, h))
        bias1 = wp.tile_broadcast(wp.tile_load(b1_in[e], shape=h), shape=(rows, h))
        bias2 = wp.tile_broadcast(wp.tile_load(b2_in[e], shape=h), shape=(rows, h))
        bias3 = wp.tile_broadcast(wp.tile_load(b3_in[e], shape=h), shape=(rows, h))
        bias_head = wp.tile_broadcast(wp.tile_load(b_head_in[e], shape=out), shape=(rows, out))

        h_a = wp.tile_zeros(shape=(rows, h), dtype=float, storage="shared")
        h_b = wp.tile_zeros(shape=(rows, h), dtype=float, storage="shared")
        w_chunk = wp.tile_zeros(shape=(chunk, h), dtype=float, storage="shared")
        if wp.static(in_chunk != chunk):  # the narrow input layer streams in its own, smaller chunks
            w_in = wp.tile_zeros(shape=(in_chunk, h), dtype=float, storage="shared")
        acc_head = wp.tile_zeros(shape=(rows, out), dtype=float, storage="shared")
        w_head = wp.tile_zeros(shape=(chunk, out), dtype=float, storage="shared")

        if wp.static(gaussian):
            xi = wp.tile_zeros(shape=(rows, d), dtype=float, storage="shared")
            xi_row = wp.tile_zeros(shape=rows, dtype=int, storage="shared")
            wp.tile_assign(xi_row, wp.tile_map(_plane_row, seq, e, n_seq))
            seq_b = wp.tile_broadcast(wp.tile_reshape(seq, shape=(rows, 1)), shape=(rows, d))
            cols = wp.tile_broadcast(wp.tile_arange(d, dtype=int, storage="shared"), shape=(rows, d))
            noise_key = wp.tile_zeros(shape=(rows, d), dtype=int, storage="shared")
            wp.tile_assign(noise_key, wp.tile_map(_noise_key, seq_b, cols, d))

        for t in range(n_steps):
            wp.tile_assign(act, wp.tile_load_indexed(actions_in, indices=seq, shape=(rows, a), offset=(0, t * a), axis=0))
            wp.tile_assign(x, wp.tile_map(_normalize, obs, m_obs, s_obs), offset=(0, 0))
            wp.tile_assign(x, wp.tile_map(_normalize, act, m_act, s_act), offset=(0, d))

            # Layer 0: x -> h_a. Weight rows past in_dim read as 0 and meet the zero padding of x.
            wp.tile_assign(h_a, bias0)
            for c in range(n_in_chunks):
                if wp.static(in_chunk == chunk):
                    for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                        wp.tile_assign(w_chunk, wp.tile_load(w0_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(x, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_a, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(x, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_a)
                else:
                    for r in range(in_chunk // sub_in):  # the slice sub_in rows at a time (STAGE_ROWS)
                        wp.tile_assign(w_in, wp.tile_load(w0_in[e], shape=(sub_in, h), offset=(c * in_chunk + r * sub_in, 0)), offset=(r * sub_in, 0))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(x, offset=(0, c * in_chunk), shape=(rows, in_chunk)), w_in, h_a, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(x, offset=(0, c * in_chunk), shape=(rows, in_chunk)), w_in, h_a)
            wp.tile_assign(h_a, wp.tile_map(_activate, h_a, activation))

            # Layer 1: h_a -> h_b.
            wp.tile_assign(h_b, bias1)
            for c in range(n_h_chunks):
                for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                    wp.tile_assign(w_chunk, wp.tile_load(w1_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                    wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_b, precision="tf32")
                else:
                    wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_b)
            wp.tile_assign(h_b, wp.tile_map(_activate, h_b, activation))

            if wp.static(depth >= 3):  # layer 2: h_b -> h_a
                wp.tile_assign(h_a, bias2)
                for c in range(n_h_chunks):
                    for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                        wp.tile_assign(w_chunk, wp.tile_load(w2_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(h_b, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_a, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(h_b, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_a)
                wp.tile_assign(h_a, wp.tile_map(_activate, h_a, activation))
            if wp.static(depth >= 4):  # layer 3: h_a -> h_b
                wp.tile_assign(h_b, bias3)
                for c in range(n_h_chunks):
                    for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                        wp.tile_assign(w_chunk, wp.tile_load(w3_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_b, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, h_b)
                wp.tile_assign(h_b, wp.tile_map(_activate, h_b, activation))

            # Head: the last hidden activation is h_b for even depth, h_a for odd depth.
            wp.tile_assign(acc_head, bias_head)
            for c in range(n_h_chunks):
                wp.tile_assign(w_head, wp.tile_load(w_head_in[e], shape=(chunk, out), offset=(c * chunk, 0)))
                if wp.static(depth % 2 == 0):
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(h_b, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(h_b, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head)
                else:
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(h_a, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head)

            # Euler step of the state, in place.
            mu = wp.tile_view(acc_head, offset=(0, 0), shape=(rows, d))
            if wp.static(gaussian):
                raw = wp.tile_view(acc_head, offset=(0, d), shape=(rows, d))
                if draw_noise != 0:
                    step_seed = _step_seed(seed_in[0], e, t, n_steps)
                    wp.tile_assign(xi, wp.tile_map(_noise_of_key, noise_key, step_seed))
                else:
                    wp.tile_assign(
                        xi, wp.tile_load_indexed(xi_in, indices=xi_row, shape=(rows, d), offset=(0, t * d), axis=0)
                    )
                wp.tile_assign(obs, wp.tile_map(_gauss_update, obs, mu, raw, o_std, o_mean, xi, consts))
            else:
                wp.tile_assign(obs, wp.tile_map(_det_update, obs, mu, o_std, o_mean, consts[0]))
            if write_obs != 0:
                wp.tile_store_indexed(obs_out, indices=out_row, t=obs, offset=(0, t * d), axis=0)

            # Reward of each row, one lane per row (tile reads need no barrier: the next write to obs
            # or act synchronizes the block first).
            for r in range(lane, rows, wp.block_dim()):
                n = wp.tile_extract(seq, r)
                if n >= 0:
                    rew = float(wp.nan)  # a non-finite prediction scores NaN
                    if _row_finite(obs, r, d):
                        rew = clamp_unit(reward_fn(obs, act, r, task_param))
                    step_rewards_out[plane, t, n] = rew

    _FUSED_KERNELS[key] = _fused_rollout
    return _with_gemm(_fused_rollout, gemm)


def _with_gemm(kernel: wp.Kernel, gemm: str) -> wp.Kernel:
    """``kernel`` with its module's ``enable_mathdx_gemm`` option for ``gemm`` (gemm_for): True for
    "mathdx" (the module hash is the same as with Warp's default, None, which defers to
    wp.config.enable_mathdx_gemm), False for "scalar". Set on the module, not in the decorator, whose
    text is part of the module hash, and re-hashed when it changes: both GEMMs of one kernel share one
    module object, since Warp names a unique module by its source. GEMM is meant to stay fixed for a
    process: a switch reloads the module at the next launch (inside a CUDA graph capture, too)."""
    want = gemm == "mathdx"
    if kernel.module.options.get("enable_mathdx_gemm") != want:
        kernel.module.options["enable_mathdx_gemm"] = want
        kernel.module.mark_modified()
    return kernel


def _fused_kernel_for(params: EnsembleMLPParams, task_name: str, tiling: TileConfig) -> tuple[wp.Kernel, Any]:
    """The tiled rollout kernel of this network, task and tiling, and the task's reward parameter."""
    reward_fn, task_param = task_reward_func(task_name)
    kernel = _fused_kernel(reward_fn, params.obs_dim, params.act_dim, params.hidden_widths[0], len(params.hidden_widths),
                           params.gaussian, tiling.rows, tiling.chunk, tiling.precision, register_cap(tiling.block_dim))
    return kernel, task_param


def rollout_shared_bytes(params: EnsembleMLPParams, tiling: TileConfig = TileConfig()) -> int:
    """Shared memory one block of the tiled rollout reserves, in bytes.

    Warp reserves shared memory for every shared tile expression of a kernel, each rounded up to 16
    bytes: the int row tiles (rows,) x 3 (sequence, environment, output row); the state (rows, D),
    actions (rows, A) and padded input (rows, P) with P = D + A rounded up to input_chunk(chunk);
    h_a, h_b (rows, H); the weight chunk (chunk, H), and the input layer's (input_chunk, H) when that
    is smaller; the head accumulator (rows, O) and weight chunk
    (chunk, O) with O = D or 2 D; the broadcast sources (normalization vectors, four hidden biases
    -- unused ones are still loaded -- and the head bias); for the Gaussian head the noise tile and
    noise keys (rows, D), the noise row tile (rows,) and the column index (D,); views (the
    reshaped sequence tile) and register tiles take none. Matches Warp 1.19's own count byte for
    byte (tests/test_kernel_rollout.py reads it from the kernel cache).
    """
    rows, chunk = tiling.rows, tiling.chunk
    d, a = params.obs_dim, params.act_dim
    h = params.hidden_widths[0]
    out = params.weights[-1].shape[2]
    total = 3 * _tile_bytes(rows)
    in_chunk = input_chunk(chunk)
    total += _tile_bytes(rows, d) + _tile_bytes(rows, a) + _tile_bytes(rows, _round_up(d + a, in_chunk))
    total += 2 * _tile_bytes(rows, h) + _tile_bytes(chunk, h)
    if in_chunk != chunk:
        total += _tile_bytes(in_chunk, h)
    total += _tile_bytes(rows, out) + _tile_bytes(chunk, out)
    total += 2 * _tile_bytes(d) + 2 * _tile_bytes(a) + 2 * _tile_bytes(d)  # normalization
    total += 4 * _tile_bytes(h) + _tile_bytes(out)  # biases
    if params.gaussian:
        total += 2 * _tile_bytes(rows, d) + _tile_bytes(rows) + _tile_bytes(d)
    return total


def check_rollout_tiled(params: EnsembleMLPParams, tiling: TileConfig = TileConfig(),
                        limit_bytes: int | None = None) -> None:
    """Raise ValueError when the tiled rollout cannot run this network (in ``limit_bytes`` of shared
    memory per block, default params.device's); the fallback path can."""
    widths = params.hidden_widths
    if len(set(widths)) != 1:
        raise ValueError(f"the tiled rollout needs equal hidden widths, got {widths}")
    if not 2 <= len(widths) <= 4:
        raise ValueError(f"the tiled rollout needs 2 to 4 hidden layers, got {len(widths)}")
    if widths[0] % tiling.chunk != 0:
        raise ValueError(f"TileConfig.chunk must divide the hidden width {widths[0]}, got chunk={tiling.chunk}")
    need = rollout_shared_bytes(params, tiling)
    limit = shared_limit_bytes(params.device) if limit_bytes is None else limit_bytes
    if need > limit:
        head = "gaussian" if params.gaussian else "deterministic"
        raise ValueError(
            f"the tiled rollout of a {len(widths)}x{widths[0]} {head} network (obs_dim {params.obs_dim}, "
            f"act_dim {params.act_dim}) needs {need} bytes of shared memory per block with rows={tiling.rows}, "
            f"chunk={tiling.chunk}, above the {limit} bytes "
            f"{'of ' + str(params.device) if limit_bytes is None else 'allowed'}; lower rows or chunk, "
            f"or use path='fallback'"
        )


# ------------------------------------------------------------------------------ workspace
@dataclasses.dataclass
class RolloutWorkspace:
    """Scratch buffers of ensemble_rollout for one ensemble, batch shape, member mode and path.

    Attributes:
        n_envs, n_particles, n_steps: B, P, T.
        member_mode: one of MEMBER_MODES.
        tiled: whether the tiled path runs (else the fallback).
        tiling: the tile sizes of the tiled path.
        step_rewards: (planes, T, N) per-member step rewards; planes = E (fixed) or 1 (random).
        counts: (E,) int32 slots per member (N in fixed mode, refilled per call in random mode).
        slots: (E, N) int32 sequence of each slot (random mode), else a (E, 1) placeholder.
        members: (N,) int32 member of each sequence (random mode), else a (1,) placeholder.
        fallback: per-step buffers of the fallback (obs_a, obs_b, act, xi, hidden scratch), or None.
        placeholder_f2: (1, 1) float32 stand-in for absent 2-D inputs and outputs.
        placeholder_seed: (1,) int32 stand-in for an absent seed.
    """

    n_envs: int
    n_particles: int
    n_steps: int
    member_mode: str
    tiled: bool
    tiling: TileConfig
    step_rewards: wp.array
    counts: wp.array
    slots: wp.array
    members: wp.array
    fallback: tuple | None
    placeholder_f2: wp.array
    placeholder_seed: wp.array

    @property
    def n_seq(self) -> int:
        return self.n_envs * self.n_particles


def allocate_rollout_workspace(
    params: EnsembleMLPParams,
    n_envs: int,
    n_particles: int,
    n_steps: int,
    member_mode: str = "fixed",
    path: str = "auto",
    tiling: TileConfig = TileConfig(),
) -> RolloutWorkspace:
    """Buffers for ensemble_rollout of B = n_envs x P = n_particles sequences of T = n_steps steps.

    path "tiled" raises ValueError (check_rollout_tiled) when the tiled path does not fit; "auto"
    picks the tiled path when it fits and the fallback otherwise.
    """
    for name, value in (("n_envs", n_envs), ("n_particles", n_particles), ("n_steps", n_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    if member_mode not in MEMBER_MODES:
        raise ValueError(f"member_mode must be one of {MEMBER_MODES}, got {member_mode!r}")
    if path not in PATHS:
        raise ValueError(f"path must be one of {PATHS}, got {path!r}")
    if path == "tiled":
        check_rollout_tiled(params, tiling)
        tiled = True
    elif path == "fallback":
        tiled = False
    else:
        try:
            check_rollout_tiled(params, tiling)
            tiled = True
        except ValueError:
            tiled = False
    device = params.device
    e, n = params.ensemble_size, n_envs * n_particles
    random = member_mode == "random"
    planes = 1 if random else e
    counts = wp.full(e, n, dtype=wp.int32, device=device)
    slots = wp.zeros((e, n) if random else (e, 1), dtype=wp.int32, device=device)
    members = wp.zeros(n if random else 1, dtype=wp.int32, device=device)
    fallback = None
    if not tiled:
        d, a = params.obs_dim, params.act_dim
        fallback = (
            wp.zeros((e, n, d), dtype=wp.float32, device=device),
            wp.zeros((e, n, d), dtype=wp.float32, device=device),
            wp.zeros((e, n, a), dtype=wp.float32, device=device),
            wp.zeros((e, n, d), dtype=wp.float32, device=device),
            allocate_scratch(params, n),
        )
    return RolloutWorkspace(
        n_envs=n_envs,
        n_particles=n_particles,
        n_steps=n_steps,
        member_mode=member_mode,
        tiled=tiled,
        tiling=tiling,
        step_rewards=wp.zeros((planes, n_steps, n), dtype=wp.float32, device=device),
        counts=counts,
        slots=slots,
        members=members,
        fallback=fallback,
        placeholder_f2=wp.zeros((1, 1), dtype=wp.float32, device=device),
        placeholder_seed=wp.zeros(1, dtype=wp.int32, device=device),
    )


# ------------------------------------------------------------------------------ host functions
def _check(name: str, arr: wp.array, shape: tuple[int, ...], dtype=wp.float32) -> None:
    if arr.dtype != dtype or tuple(arr.shape) != tuple(shape):
        raise ValueError(
            f"{name} must be a {wp.types.type_repr(dtype)} array of shape {tuple(shape)}, "
            f"got {wp.types.type_repr(arr.dtype)} {tuple(arr.shape)}"
        )
    if not arr.is_contiguous:
        raise ValueError(f"{name} must be contiguous")


def _seed_array(seed: int | wp.array, device) -> wp.array:
    if isinstance(seed, wp.array):
        if tuple(seed.shape) != (1,) or seed.dtype != wp.int32:
            raise ValueError(f"seed array must be int32 of shape (1,), got {seed.dtype} {tuple(seed.shape)}")
        return seed
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int or a (1,) int32 array, got {seed!r}")
    return wp.array([seed], dtype=wp.int32, device=device)


def draw_noise(params: EnsembleMLPParams, seed: int | wp.array, xi_out: wp.array) -> None:
    """Write the Gaussian-head noise the rollout draws for ``seed``, for references and tests.

    Args:
        params: the ensemble (its device).
        seed: int, or (1,) int32 device array.
        xi_out: (E, N, T, D) float32, written with xi[e, n, t, j] (see the module docstring).
    """
    if xi_out.ndim != 4 or xi_out.dtype != wp.float32 or xi_out.shape[0] != params.ensemble_size:
        raise ValueError(f"xi_out must be a float32 array of shape (E, N, T, D), got {xi_out.dtype} {xi_out.shape}")
    if xi_out.shape[3] != params.obs_dim:
        raise ValueError(f"xi_out's last axis must be obs_dim = {params.obs_dim}, got {xi_out.shape[3]}")
    seed_arr = _seed_array(seed, params.device)
    wp.launch(_draw_noise, dim=xi_out.shape, inputs=[seed_arr, xi_out.shape[2]], outputs=[xi_out], device=params.device)


def compile_rollout_aot(params: EnsembleMLPParams, task_name: str, tiling: TileConfig, arch: int,
                        use_ptx: bool = False) -> list[Path]:
    """Compile the tiled rollout of this network, task and tiling for CUDA architecture ``arch``
    without a GPU (NVRTC), into Warp's kernel cache, under the entry a launch with
    ``tiling.block_dim`` on such a GPU looks up; returns the files written (tools/aot_compile.py)."""
    check_rollout_tiled(params, tiling, limit_bytes=1 << 30)  # the GPU's limit is checked at launch there
    module = _fused_kernel_for(params, task_name, tiling)[0].module
    previous = module.options["block_dim"]
    module.options["block_dim"] = tiling.block_dim  # compile_aot_module builds the module's default block_dim
    try:
        return [Path(f) for f in wp.compile_aot_module(module, arch=arch, use_ptx=use_ptx)]
    finally:
        module.options["block_dim"] = previous


def warm_up_rollout(
    params: EnsembleMLPParams, task_name: str, path: str = "auto", tiling: TileConfig = TileConfig()
) -> bool:
    """Compile (or load from Warp's kernel cache) every module ensemble_rollout launches for this
    network, task, path and tiling, by running a 1 x 1 x 1 rollout; call it before timing or
    capturing. The first CUDA compile of a tiled variant takes minutes (tile_matmul code generation).

    Returns:
        whether the tiled path runs.
    """
    ws = allocate_rollout_workspace(params, 1, 1, 1, "fixed", path, tiling)
    device = params.device
    z = lambda *shape: wp.zeros(shape, dtype=wp.float32, device=device)  # noqa: E731
    seed = wp.zeros(1, dtype=wp.int32, device=device) if params.gaussian else None
    ensemble_rollout(params, task_name, z(1, params.obs_dim), z(1, 1, 1, params.act_dim), z(1, 1), ws, seed=seed)
    wp.synchronize_device(device)
    return ws.tiled


def ensemble_rollout(
    params: EnsembleMLPParams,
    task_name: str,
    start: wp.array,
    actions: wp.array,
    returns_out: wp.array,
    workspace: RolloutWorkspace,
    *,
    member_returns_out: wp.array | None = None,
    rewards_out: wp.array | None = None,
    obs_out: wp.array | None = None,
    seed: int | wp.array | None = None,
    xi: wp.array | None = None,
    members_out: wp.array | None = None,
) -> None:
    """Roll every action sequence out with the ensemble and score it with the task's reward.

    Args:
        params: the ensemble (kernels.ensemble_mlp.params_from_torch).
        task_name: a key of kernels.rewards.REWARD_IDS; its (obs_dim, act_dim) must match params.
        start: (B, D) float32 start observations.
        actions: (B, P, T, A) float32 action sequences.
        returns_out: (B, P) written with the return sum_t r_t, averaged over members (fixed mode) or
            of the sequence's member (random mode). NaN where a prediction diverged.
        workspace: from allocate_rollout_workspace(params, B, P, T, member_mode, path, tiling); it
            fixes the member mode and the path.
        member_returns_out: (E, B, P) (fixed) or (1, B, P) (random) written with each member's return.
        rewards_out: (B, P, T) written with the step rewards, averaged like returns_out.
        obs_out: (E, N, T, D) (fixed) or (1, N, T, D) (random) written with the predicted
            observation after each step; sequence n = b P + p (Warp arrays have at most 4 axes).
        seed: int or (1,) int32 device array; the Gaussian head's drawn noise and random mode's
            member draw. Required unless the head is deterministic (or xi is given) in fixed mode.
        xi: (E, N, T, D) float32 noise of the Gaussian head, used instead of drawing it; sequence
            n = b P + p.
        members_out: random mode: (B, P) int32 written with the member of each sequence (the
            workspace's own buffer when None).

    Launches: tiled path 2 (rollout, reduce), fallback 2 + T (L + 3) with L hidden layers; random
    mode adds a memset and the member draw. All are CUDA-graph capturable when seed is a device
    array (an int seed allocates a (1,) array per call) and the kernel variant is already compiled
    (its first call compiles it: warm up before capturing or timing).
    """
    ws = workspace
    device = params.device
    e, d, a = params.ensemble_size, params.obs_dim, params.act_dim
    b, p, t_steps = ws.n_envs, ws.n_particles, ws.n_steps
    n = b * p
    random = ws.member_mode == "random"
    planes = 1 if random else e
    task_id = check_task_arrays(task_name, d, a)
    if tuple(ws.step_rewards.shape) != (planes, t_steps, n) or ws.counts.shape[0] != e:
        raise ValueError("workspace was allocated for another ensemble size or member mode")
    _check("start", start, (b, d))
    _check("actions", actions, (b, p, t_steps, a))
    _check("returns_out", returns_out, (b, p))
    if member_returns_out is not None:
        _check("member_returns_out", member_returns_out, (planes, b, p))
    if rewards_out is not None:
        _check("rewards_out", rewards_out, (b, p, t_steps))
    if obs_out is not None:
        _check("obs_out", obs_out, (planes, n, t_steps, d))
    if not params.gaussian and xi is not None:
        raise ValueError("xi must be None for the deterministic head")
    if xi is not None:
        _check("xi", xi, (e, n, t_steps, d))
    needs_seed = random or (params.gaussian and xi is None)
    if needs_seed and seed is None:
        raise ValueError("seed is required for random member mode and for drawn noise of the Gaussian head")
    seed_arr = _seed_array(seed, device) if seed is not None else ws.placeholder_seed
    if members_out is not None:
        if not random:
            raise ValueError("members_out is only written in random member mode")
        _check("members_out", members_out, (b, p), wp.int32)

    actions2 = actions.reshape((n, t_steps * a))
    xi2 = xi.reshape((e * n, t_steps * d)) if xi is not None else ws.placeholder_f2
    obs2 = obs_out.reshape((planes * n, t_steps * d)) if obs_out is not None else ws.placeholder_f2

    if random:
        members = members_out.reshape((n,)) if members_out is not None else ws.members
        ws.counts.zero_()
        wp.launch(_assign_members, dim=n, inputs=[seed_arr, e], outputs=[members, ws.counts, ws.slots], device=device)

    if ws.tiled:
        _launch_tiled(params, ws, task_name, start, actions2, xi2, seed_arr, xi is None, obs2, obs_out is not None)
    else:
        _launch_fallback(params, ws, task_id, start, actions2, xi2, seed_arr, xi is None, obs2, obs_out is not None)

    wp.launch(
        _reduce_returns,
        dim=n,
        inputs=[ws.step_rewards, int(member_returns_out is not None), int(rewards_out is not None)],
        outputs=[
            returns_out.reshape((n,)),
            member_returns_out.reshape((planes, n)) if member_returns_out is not None else None,
            rewards_out.reshape((n, t_steps)) if rewards_out is not None else None,
        ],
        device=device,
    )


def _launch_tiled(
    params: EnsembleMLPParams,
    ws: RolloutWorkspace,
    task_name: str,
    start: wp.array,
    actions2: wp.array,
    xi2: wp.array,
    seed_arr: wp.array,
    draw: bool,
    obs2: wp.array,
    write_obs: bool,
) -> None:
    """The whole horizon in one tiled launch (actions2 (N, T A), xi2 (E N, T D), obs2 (planes N, T D))."""
    tiling = ws.tiling
    h = params.hidden_widths[0]
    depth = len(params.hidden_widths)
    kernel, task_param = _fused_kernel_for(params, task_name, tiling)
    hidden_w = list(params.weights[1:-1]) + [params.weights[1]] * (3 - (depth - 1))  # unread fillers
    hidden_b = list(params.biases[1:-1]) + [params.biases[1]] * (3 - (depth - 1))
    n_slots = ws.slots.shape[1] if ws.member_mode == "random" else ws.n_seq
    wp.launch_tiled(
        kernel,
        dim=(params.ensemble_size, (n_slots + tiling.rows - 1) // tiling.rows),
        inputs=[
            start,
            actions2,
            ws.slots,
            ws.counts,
            xi2,
            seed_arr,
            params.in_mean,
            params.in_std,
            params.weights[0],
            params.biases[0],
            hidden_w[0],
            hidden_b[0],
            hidden_w[1],
            hidden_b[1],
            hidden_w[2],
            hidden_b[2],
            params.weights[-1],
            params.biases[-1],
            params.out_mean,
            params.out_std,
            ws.n_particles,
            ws.n_steps,
            int(ws.member_mode == "random"),
            int(draw),
            int(write_obs),
            task_param,
            params.activation,
            wp.vec3(params.dt, params.s_min, params.s_max),
            _round_up(params.obs_dim + params.act_dim, input_chunk(tiling.chunk)) // input_chunk(tiling.chunk),
            h // tiling.chunk,
        ],
        outputs=[ws.step_rewards, obs2],
        block_dim=tiling.block_dim,
        device=params.device,
    )


def _launch_fallback(
    params: EnsembleMLPParams,
    ws: RolloutWorkspace,
    task_id: int,
    start: wp.array,
    actions2: wp.array,
    xi2: wp.array,
    seed_arr: wp.array,
    draw: bool,
    obs2: wp.array,
    write_obs: bool,
) -> None:
    """Per step: inputs, the per-layer network step of kernels/ensemble_mlp.py, reward (L + 3 launches)."""
    obs_a, obs_b, act, xi_buf, scratch = ws.fallback
    e, n = params.ensemble_size, ws.n_seq
    random_mode = int(ws.member_mode == "random")
    noise = 0 if not params.gaussian else (1 if draw else 2)
    device = params.device
    for t in range(ws.n_steps):
        wp.launch(
            _fallback_inputs,
            dim=(e, n),
            inputs=[start, actions2, ws.slots, ws.counts, xi2, seed_arr, ws.n_particles, t, ws.n_steps, random_mode, noise],
            outputs=[obs_a, act, xi_buf],
            device=device,
        )
        ensemble_step(params, obs_a, act, obs_b, xi=xi_buf if params.gaussian else None, scratch=scratch)
        wp.launch(
            _fallback_reward,
            dim=(e, n),
            inputs=[obs_b, act, ws.slots, ws.counts, task_id, t, random_mode, int(write_obs)],
            outputs=[ws.step_rewards, obs2],
            device=device,
        )
        obs_a, obs_b = obs_b, obs_a
