"""Tiling, layout and workspace of the fused rollout (kernels/rollout.py): tile sizes (TileConfig and the
build knobs it carries: GEMM, weight staging rows, register cap), the rule auto_tiling picks them by,
the shared memory one block of the tiled kernel reserves, and the scratch buffers of a rollout.

Nothing here reads the environment at import: WARPMB_GEMM, WARPMB_STAGE_ROWS and WARPMB_MIN_BLOCKS set
the defaults of a TileConfig's fields when the config is made.

Shapes: E members, B environments, P particles, N = B P sequences, T steps, obs_dim D, act_dim A,
hidden width H.
"""

from __future__ import annotations

import dataclasses
import os

import warp as wp

from . import choice_from_env, init_warp
from .ensemble_mlp import EnsembleMLPParams, _round_up, _tile_bytes, allocate_scratch, shared_limit_bytes

PRECISIONS: tuple[str, ...] = ("fp32", "tf32", "fp16", "bf16")
"""Matmul precisions of the tiled path (TileConfig.precision)."""

LOW_PRECISIONS: tuple[str, ...] = ("fp16", "bf16")
"""The precisions whose matmul inputs (weights, normalized inputs, activations) are stored in 16 bits."""


def storage_dtype(precision: str):
    """The Warp dtype the tiled rollout stores matmul inputs in at ``precision``: wp.float16,
    wp.bfloat16, or float32 (fp32, tf32)."""
    return {"fp16": wp.float16, "bf16": wp.bfloat16}.get(precision, wp.float32)

MEMBER_MODES: tuple[str, ...] = ("fixed", "random")
"""How sequences meet members: every member for every sequence, or one seeded member per sequence."""

PATHS: tuple[str, ...] = ("auto", "tiled", "fallback")
"""Which path ensemble_rollout takes: "auto" = tiled when check_rollout_tiled passes, else fallback."""


# ------------------------------------------------------------------------------ build knobs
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
    """TileConfig.stage_rows's default: ``WARPMB_STAGE_ROWS`` (8 when unset), read now."""
    return _int_from_env("WARPMB_STAGE_ROWS", 8, 0, None, "0 (whole chunks) or a row count >= 1")


GEMMS: tuple[str, ...] = ("auto", "scalar", "mathdx", "register")
"""How the tiled path's matmuls run (TileConfig.gemm, default ``WARPMB_GEMM``): "register",
kernels/dense_layer.py's layer with its accumulators in registers and a double-buffered weight slice
(on the CPU too; no TF32; the head too where register_head), "scalar", Warp's
register-blocked scalar GEMM (module option ``enable_mathdx_gemm=False``; what the CPU always runs; an
sm_90 variant compiled in 2-7 s on the 2-core development CPU against 8-38 s with cuBLASDx; with fp16 or
bf16 inputs it converts them to fp32 and uses no tensor cores), "mathdx", Warp's cuBLASDx GEMM (LTO; the
only one with TF32, and the one with tensor cores for fp16/bf16 inputs and fp32 accumulation), or
"auto" (the default): scalar for fp32, cuBLASDx for TF32, fp16 and bf16 (gemm_for). Measured on an H200 (2026-12-16, bench, auto tiling, fp32): scalar against
cuBLASDx walker B = 1/16/64 4.28/16.62/64.61 ms against 4.67/19.09/74.50, cartpole 1.95/6.28/24.53
against 1.94/6.85/26.12: cuBLASDx reads and writes the whole (rows x H) accumulator in shared memory
for every (rows x chunk)(chunk x H) product."""


def _gemm_from_env() -> str:
    """TileConfig.gemm's default: ``WARPMB_GEMM`` ("auto" when unset), read now."""
    return choice_from_env("WARPMB_GEMM", "auto", GEMMS)


def _min_blocks_from_env() -> int:
    """TileConfig.min_blocks's default: ``WARPMB_MIN_BLOCKS`` (1 when unset), read now."""
    return _int_from_env("WARPMB_MIN_BLOCKS", 1, 1, 32, "a block count per SM from 1 to 32")


def gemm_for(precision: str, gemm: str | None = None) -> str:
    """The GEMM ("scalar", "mathdx" or "register") the tiled rollout uses at ``precision`` under ``gemm``
    (one of GEMMS; None: WARPMB_GEMM's, read now); ValueError for TF32 with the scalar or register GEMM
    (they would compute in fp32). fp16 and bf16 run on any (scalar and register accumulate their
    products in fp32 too, without tensor cores)."""
    gemm = _gemm_from_env() if gemm is None else gemm
    if gemm == "auto":
        return "scalar" if precision == "fp32" else "mathdx"
    if precision == "tf32" and gemm != "mathdx":
        raise ValueError(f"precision 'tf32' needs WARPMB_GEMM=mathdx or auto (the {gemm} GEMM computes in fp32), "
                         f"got {gemm!r}")
    return gemm


def stage_rows_for(stage: int, chunk: int) -> int:
    """Rows per staging tile of a ``chunk``-row weight slice: the largest divisor of chunk <= stage
    (stage 0: the whole chunk)."""
    if stage <= 0 or stage >= chunk:
        return chunk
    return max(r for r in range(1, stage + 1) if chunk % r == 0)


SM_REGISTERS = 65536
"""32-bit registers per SM (compute capability 7.0 to 9.0): a block of block_dim threads launches only if
block_dim x registers per thread fits."""

SM_WARPS = 64
"""Resident warps per SM (compute capability 8.0 and 9.0)."""


def register_cap(block_dim: int, min_blocks: int | None = None) -> int | None:
    """Registers per thread for the tiled rollout's blocks of ``block_dim`` threads, ``min_blocks``
    (default WARPMB_MIN_BLOCKS's, read now) of them per SM (None: the compiler's own limit, 255). The
    fused kernel with cuBLASDx used all 255 (sm_90 cubins, 2026-12-16), so a block of more than 256
    threads would not launch without a cap. Registers go to whole warps, 8 per thread at a time: 288
    threads (9 warps) get 224, 384 get 168, 512 get 128, two blocks of 256 get 128. ValueError when the
    blocks exceed an SM's SM_WARPS warps."""
    blocks = _min_blocks_from_env() if min_blocks is None else min_blocks
    warps = -(-block_dim // 32) * blocks
    if warps > SM_WARPS:
        raise ValueError(f"{blocks} block(s) of {block_dim} threads per SM (WARPMB_MIN_BLOCKS) are {warps} warps; "
                         f"an SM holds {SM_WARPS}")
    cap = SM_REGISTERS // (32 * warps) // 8 * 8
    return None if cap >= 255 else cap


# ------------------------------------------------------------------------------ tile sizes
@dataclasses.dataclass(frozen=True)
class TileConfig:
    """Compile-time tile sizes and build knobs of the tiled path (each distinct value of the tile sizes,
    precision, staging rows and register cap compiles a new module; ``gemm`` is an option of that
    module, which Warp hashes too).

    Attributes:
        rows: slots (sequences of one member) per block; state tiles are (rows, D).
        chunk: weight rows streamed through shared memory per matmul; must divide the hidden width.
        block_dim: threads per block on CUDA (Warp runs 1 per block on the CPU unless
            wp.config.enable_cpu_blocks is set).
        precision: one of PRECISIONS. "fp32"; "tf32": the matmuls take TF32 inputs with fp32
            accumulation (tensor cores; Warp's cuBLASDx GEMM on compute capability >= 8.0, elsewhere
            fp32 with a warning at compile time), storage stays fp32; "fp16" or "bf16" (mixed
            precision): the matmul inputs -- weights (rounded from the fp32 parameters before every
            launch), normalized inputs and activations -- are stored in 16 bits and multiplied with
            fp32 accumulation, which holds the pre-activations. The state, the biases, the Euler step
            and the rewards stay fp32 in every precision.
        gemm: how the matmuls run, one of GEMMS (gemm_for); default ``WARPMB_GEMM``, else "auto".
            "register" (kernels/dense_layer.py) runs on the CPU as well (the others are CUDA choices:
            the CPU always runs the scalar GEMM) and changes the shared tiles (rollout_shared_bytes).
        stage_rows: weight rows per register tile on the way from global to shared memory (0: the
            whole chunk at once, as before 2026-12-16; stage_rows_for makes it divide each chunk);
            default ``WARPMB_STAGE_ROWS``, else 8. A weight slice reaches shared memory through a
            register tile (tile_load, then tile_assign); a (32 x 256) slice on 128 threads is 64 floats
            per thread in a kernel that uses all 255 registers. Spills per thread in the sm_90 cubins,
            whole chunk -> 8 rows (shared memory unchanged; 2026-12-16): walker det 8x32x128 880 -> 0
            bytes, 64x32x256 1016 -> 560; walker stoch 8x32x128 2720 -> 272; finger det 16x32x128
            2368 -> 464.
        min_blocks: blocks per SM the register cap leaves room for (register_cap, max_registers);
            default ``WARPMB_MIN_BLOCKS``, else 1; auto_tiling does not look at it. Registers are one
            of the two limits of B = 64's one 8-warp block per SM (ncu, H200, 2026-12-16; shared memory
            the other, which already allows only one 64-row block): 2 with 32-row blocks (about 110 KB
            of shared memory for walker) gives the compiler 128 registers per thread, two blocks per
            SM, and more spills.

    The environment variables are read when a config is made (not at import); ``str`` and ``parse``
    name the tile sizes, the register GEMM (``-register``) and the precision only.
    """

    rows: int = 16
    chunk: int = 16
    block_dim: int = 128
    precision: str = "fp32"
    gemm: str = dataclasses.field(default_factory=_gemm_from_env)
    stage_rows: int = dataclasses.field(default_factory=_stage_rows_from_env)
    min_blocks: int = dataclasses.field(default_factory=_min_blocks_from_env)

    def __post_init__(self) -> None:
        for name in ("rows", "chunk", "block_dim", "min_blocks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TileConfig.{name} must be an int >= 1, got {value!r}")
        if self.block_dim > 1024:
            raise ValueError(f"TileConfig.block_dim must be <= 1024, got {self.block_dim}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TileConfig.precision {self.precision!r} is not known; allowed: {', '.join(PRECISIONS)}")
        if self.gemm not in GEMMS:
            raise ValueError(f"TileConfig.gemm {self.gemm!r} is not known; allowed: {', '.join(GEMMS)}")
        if isinstance(self.stage_rows, bool) or not isinstance(self.stage_rows, int) or self.stage_rows < 0:
            raise ValueError(f"TileConfig.stage_rows must be an int >= 0, got {self.stage_rows!r}")

    @property
    def max_registers(self) -> int | None:
        """Registers per thread the kernel is built with: register_cap(block_dim, min_blocks)."""
        return register_cap(self.block_dim, self.min_blocks)

    @classmethod
    def parse(cls, text: str) -> "TileConfig":
        """``"rows,chunk,block_dim[,register][,precision]"`` (e.g. ``"16,32,128"``, ``"8,32,128,fp16"``,
        ``"64x16x256-register"``) -> TileConfig (the other fields at their defaults; ``register``: the
        register GEMM, else WARPMB_GEMM's); ValueError names the text."""
        parts = text.replace("x", ",").replace("-", ",").split(",")
        precision = parts.pop() if len(parts) >= 4 and parts[-1] != "register" else "fp32"
        register = len(parts) == 4 and parts[-1] == "register"
        if register:
            parts.pop()
        try:
            rows, chunk, block_dim = (int(x) for x in parts)
        except ValueError:
            raise ValueError(f"tiling {text!r} must be three integers rows,chunk,block_dim, optionally 'register' "
                             f"(the register GEMM) and a precision ({', '.join(PRECISIONS)}), e.g. 16,32,128, "
                             f"8,32,128,tf32 or 64,16,256,register") from None
        try:
            if register:
                return cls(rows, chunk, block_dim, precision, gemm="register")
            return cls(rows, chunk, block_dim, precision)
        except ValueError as e:
            raise ValueError(f"tiling {text!r}: {e}") from None

    def __str__(self) -> str:
        return (f"{self.rows}x{self.chunk}x{self.block_dim}" + ("-register" if self.gemm == "register" else "")
                + ("" if self.precision == "fp32" else f"-{self.precision}"))


AUTO_ROWS: tuple[int, ...] = (64, 32, 16, 8)
"""Rows per block that auto_tiling chooses from, largest first."""


def auto_tiling(params: EnsembleMLPParams, seqs_per_member: int, precision: str = "fp32") -> TileConfig:
    """Tile sizes for a rollout of ``seqs_per_member`` sequences per ensemble member, with matmuls in
    ``precision`` (TileConfig.precision; fp16/bf16's smaller tiles can let larger blocks fit).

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
    return pick_tiling(params, seqs_per_member, device.sm_count, precision=precision)


def pick_tiling(params: EnsembleMLPParams, seqs_per_member: int, n_sm: int, limit_bytes: int | None = None,
                precision: str = "fp32") -> TileConfig:
    """auto_tiling's rule for a device of ``n_sm`` SMs and ``limit_bytes`` of shared memory per block
    (default: params.device's), at ``precision``."""
    width = params.hidden_widths[0]
    chunk = 32 if width % 32 == 0 else 16
    fitting = []
    for rows in AUTO_ROWS:
        tiling = TileConfig(rows, chunk, 256, precision)
        try:
            check_rollout_tiled(params, tiling, limit_bytes)
        except ValueError:
            continue
        fitting.append(tiling)
        if params.ensemble_size * -(-seqs_per_member // rows) >= n_sm:
            return tiling
    return fitting[-1] if fitting else TileConfig(precision=precision)


def tilings_that_fit(params: EnsembleMLPParams, tiling: TileConfig, limit_bytes: int | None = None) -> list[TileConfig]:
    """``tiling`` with each rows of AUTO_ROWS and 4, then with chunk 16, whose block fits ``limit_bytes``
    (default: params.device's shared memory per block): what to offer when ``tiling`` does not."""
    out = []
    for chunk in dict.fromkeys((tiling.chunk, 16)):
        for rows in (*AUTO_ROWS, 4):
            cand = dataclasses.replace(tiling, rows=rows, chunk=chunk)
            try:
                check_rollout_tiled(params, cand, limit_bytes)
            except ValueError:
                continue
            out.append(cand)
    return out


def head_width(out: int) -> int:
    """Columns of the head under the register GEMM: its O = D or 2 D outputs rounded up to a multiple of
    32 (a warp's lanes), the extra columns zero weights and biases (RolloutWorkspace.head)."""
    return _round_up(out, 32)


def register_head(out: int) -> bool:
    """Whether the register GEMM computes the head too (from weights padded to head_width(O) columns):
    where the padding adds at most a third to its O outputs (walker's 24 -> 32 and 48 -> 64; not
    cartpole's 5 -> 32, whose padded head was slower than the scalar GEMM's; docs/performance.md)."""
    return 3 * head_width(out) <= 4 * out


def input_chunk(chunk: int) -> int:
    """Weight rows per streamed chunk of the input layer: at most 16, so the input (obs + act, often
    under 32 wide) is padded little while the hidden layers stream in larger chunks."""
    return min(chunk, 16)


# ------------------------------------------------------------------------------ shared memory
def rollout_shared_bytes(params: EnsembleMLPParams, tiling: TileConfig | None = None) -> int:
    """Shared memory one block of the tiled rollout reserves, in bytes (``tiling`` None: TileConfig()).

    Warp reserves shared memory for every shared tile expression of a kernel, each rounded up to 16
    bytes: the int row tiles (rows,) x 3 (sequence, environment, output row); the state (rows, D),
    actions (rows, A) and padded input (rows, P) with P = D + A rounded up to input_chunk(chunk);
    the pre-activations (rows, H) and the activations (rows, H); the weight chunk (chunk, H), and the
    input layer's (input_chunk, H) when that is smaller; the head accumulator (rows, O) and weight
    chunk (chunk, O) with O = D or 2 D; the padded input, the activations and the weight chunks in 2
    bytes per entry at fp16/bf16 (storage_dtype), everything else in 4; the broadcast sources
    (normalization vectors, four hidden biases -- unused ones are still loaded -- and the head bias).
    With the register GEMM: no pre-activations, no input-layer chunk and no hidden biases, but two
    (chunk, H) weight slices; where register_head(O) also no head bias and weight chunk: the head reads a
    view of the slices (or two (chunk, O') slices of its own when O' = head_width(O) > H) into a head
    accumulator (rows, O'). For the Gaussian head the noise tile and noise keys (rows, D), the noise row
    tile (rows,) and the column index (D,); views (the reshaped sequence tile, the head's view of the
    weight slices) and register tiles take none. Matches Warp 1.20's own count byte for byte
    (tests/test_kernel_rollout.py reads it from the kernel cache).
    """
    tiling = TileConfig() if tiling is None else tiling
    rows, chunk = tiling.rows, tiling.chunk
    d, a = params.obs_dim, params.act_dim
    h = params.hidden_widths[0]
    out = params.weights[-1].shape[2]
    lo = 2 if tiling.precision in LOW_PRECISIONS else 4  # bytes per stored matmul input
    total = 3 * _tile_bytes(rows)
    in_chunk = input_chunk(chunk)
    total += _tile_bytes(rows, d) + _tile_bytes(rows, a) + _tile_bytes(rows, _round_up(d + a, in_chunk), itemsize=lo)
    if tiling.gemm == "register":  # the activations and the double buffer of weight slices
        total += _tile_bytes(rows, h, itemsize=lo) + _tile_bytes(2 * chunk, h, itemsize=lo)
    else:
        total += _tile_bytes(rows, h) + _tile_bytes(rows, h, itemsize=lo) + _tile_bytes(chunk, h, itemsize=lo)
        if in_chunk != chunk:
            total += _tile_bytes(in_chunk, h, itemsize=lo)
        total += 4 * _tile_bytes(h)  # hidden biases
    if tiling.gemm == "register" and register_head(out):  # the head's output (and slices, when wider than H)
        o = head_width(out)
        total += _tile_bytes(rows, o) + (_tile_bytes(2 * chunk, o, itemsize=lo) if o > h else 0)
    else:  # its accumulator, weight chunk and bias
        total += _tile_bytes(rows, out) + _tile_bytes(chunk, out, itemsize=lo) + _tile_bytes(out)
    total += 2 * _tile_bytes(d) + 2 * _tile_bytes(a) + 2 * _tile_bytes(d)  # normalization
    if params.gaussian:
        total += 2 * _tile_bytes(rows, d) + _tile_bytes(rows) + _tile_bytes(d)
    return total


def check_rollout_tiled(params: EnsembleMLPParams, tiling: TileConfig | None = None,
                        limit_bytes: int | None = None) -> None:
    """Raise ValueError when the tiled rollout cannot run this network in ``tiling`` (None:
    TileConfig()) in ``limit_bytes`` of shared memory per block (default params.device's); the fallback
    path can."""
    tiling = TileConfig() if tiling is None else tiling
    widths = params.hidden_widths
    if len(set(widths)) != 1:
        raise ValueError(f"the tiled rollout needs equal hidden widths, got {widths}")
    if not 2 <= len(widths) <= 4:
        raise ValueError(f"the tiled rollout needs 2 to 4 hidden layers, got {len(widths)}")
    if widths[0] % tiling.chunk != 0:
        raise ValueError(f"TileConfig.chunk must divide the hidden width {widths[0]}, got chunk={tiling.chunk}")
    if tiling.gemm == "register":
        if widths[0] % 32 != 0 or tiling.chunk % 4 != 0 or (tiling.block_dim % 32 != 0 and 32 % tiling.block_dim != 0):
            raise ValueError(f"the register GEMM needs a hidden width that is a multiple of 32 (got {widths[0]}), "
                             f"a chunk that is a multiple of 4 (got {tiling.chunk}) and whole warps per block "
                             f"(got block_dim {tiling.block_dim})")
        if tiling.precision == "tf32":
            raise ValueError("the register GEMM computes in fp32, fp16 or bf16, not tf32")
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
        low_weights: the tiled path at fp16/bf16: one array per weight of params.weights, same shape,
            in storage_dtype(tiling.precision), refreshed from the fp32 weights before every launch;
            else None. (The fallback computes in fp32 at every precision.)
        head: the tiled path with the register GEMM where register_head(O): the head's weights (E, H, O') in
            storage_dtype(tiling.precision) and biases (E, O') float32, O' = head_width(O), refreshed
            before every launch (columns past O stay zero); else None.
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
    low_weights: tuple | None
    head: tuple | None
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
    tiling: TileConfig | None = None,
) -> RolloutWorkspace:
    """Buffers for ensemble_rollout of B = n_envs x P = n_particles sequences of T = n_steps steps,
    in ``tiling`` (None: TileConfig()).

    path "tiled" raises ValueError (check_rollout_tiled) when the tiled path does not fit; "auto"
    picks the tiled path when it fits and the fallback otherwise.
    """
    init_warp()
    tiling = TileConfig() if tiling is None else tiling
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
    low_weights = None
    if tiled and tiling.precision in LOW_PRECISIONS:
        dtype = storage_dtype(tiling.precision)
        low_weights = tuple(wp.zeros(w.shape, dtype=dtype, device=device) for w in params.weights)
    head = None
    _, h_last, out = params.weights[-1].shape
    if tiled and tiling.gemm == "register" and register_head(out):
        head = (wp.zeros((e, h_last, head_width(out)), dtype=storage_dtype(tiling.precision), device=device),
                wp.zeros((e, head_width(out)), dtype=wp.float32, device=device))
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
        low_weights=low_weights,
        head=head,
        placeholder_f2=wp.zeros((1, 1), dtype=wp.float32, device=device),
        placeholder_seed=wp.zeros(1, dtype=wp.int32, device=device),
    )
