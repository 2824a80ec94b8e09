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
- tiled (fast, kernels/rollout_fused.py): one tiled launch for all T steps. Block (e, k) owns `rows`
  slots of member e and keeps their state in shared memory for the whole horizon; every step streams
  the member's weights through one (chunk, H) shared tile, and one lane per row scores the reward.
  With the register GEMM (TileConfig.gemm "register", kernels/dense_layer.py) each hidden layer keeps
  its outputs in registers and streams the weights through two (chunk, H) tiles copied ahead. At
  fp16/bf16 (TileConfig.precision) the weights, normalized inputs and activations are stored in 16
  bits and multiplied with fp32 accumulation; state and rewards stay fp32. One
  compiled module per (task reward function, obs_dim, act_dim, width, depth, head, rows, chunk, matmul
  precision, register cap, weight staging rows) and block_dim -- one per
  paper network; the task's reward is compiled in because tile indices are bounds-checked at compile
  time, and walker stand/walk/run share one module (the move speed is a run-time argument), as do
  the activation, dt, std bounds, E, B, P, T, member mode and noise source. check_rollout_tiled
  raises ValueError before compiling or launching when the block's shared memory does not fit.
- fallback (any size, kernels/rollout_fallback.py): per step, the per-layer kernels of
  kernels/ensemble_mlp.py plus an input and a reward kernel; one shared compiled module for every
  network shape.
Both end with one reduce launch (returns, member returns, member-mean rewards). Random mode adds one
memset and one assignment launch before them (kernels/rollout_common.py, with the device functions
both paths share).

Tile sizes and the tiled kernel's build knobs are a TileConfig (kernels/rollout_tiling.py, with the
tiling rule, the shared-memory count and the workspace): its GEMM, weight staging rows and the blocks
per SM its register cap leaves room for default to WARPMB_GEMM, WARPMB_STAGE_ROWS and
WARPMB_MIN_BLOCKS, read when the config is made. This module is the public API over those modules;
importing it reads no environment variable and does not initialise Warp.

Shapes: E members, B environments, P particles, N = B P sequences, T steps, obs_dim D, act_dim A.
Launches go to the current Warp stream of params.device; on CUDA, wrap calls in
wp.ScopedStream(wp.stream_from_torch()) so they order with torch's work on the same tensors.
"""

from __future__ import annotations

import warp as wp

from .ensemble_mlp import EnsembleMLPParams
from .rewards import check_task_arrays
from .rollout_common import assign_members, launch_draw_noise, reduce_returns
from .rollout_fallback import launch_fallback
from .rollout_fused import _FUSED_KERNELS, _fused_kernel, _fused_kernel_for, _with_gemm, compile_rollout_aot, launch_tiled
from .rollout_tiling import (
    AUTO_ROWS,
    GEMMS,
    LOW_PRECISIONS,
    MEMBER_MODES,
    PATHS,
    PRECISIONS,
    SM_REGISTERS,
    SM_WARPS,
    RolloutWorkspace,
    TileConfig,
    _gemm_from_env,
    _int_from_env,
    _min_blocks_from_env,
    _stage_rows_from_env,
    allocate_rollout_workspace,
    auto_tiling,
    check_rollout_tiled,
    gemm_for,
    head_width,
    input_chunk,
    pick_tiling,
    register_cap,
    register_head,
    rollout_shared_bytes,
    stage_rows_for,
    storage_dtype,
    tilings_that_fit,
)

__all__ = [
    "AUTO_ROWS", "GEMMS", "LOW_PRECISIONS", "MEMBER_MODES", "PATHS", "PRECISIONS", "SM_REGISTERS", "SM_WARPS", "RolloutWorkspace",
    "TileConfig", "allocate_rollout_workspace", "auto_tiling", "check_rollout_tiled", "compile_rollout_aot",
    "draw_noise", "ensemble_rollout", "gemm_for", "head_width", "input_chunk", "pick_tiling", "register_cap",
    "register_head", "rollout_shared_bytes", "stage_rows_for", "storage_dtype", "tilings_that_fit",
    "warm_up_rollout",
]
# Private names tests and tools reach: _FUSED_KERNELS, _fused_kernel, _fused_kernel_for, _with_gemm (the
# tiled kernel's cache and builder) and the environment readers _gemm_from_env, _stage_rows_from_env,
# _min_blocks_from_env, _int_from_env.

_ENV_DEFAULTS = {"GEMM": _gemm_from_env, "STAGE_ROWS": _stage_rows_from_env, "MIN_BLOCKS": _min_blocks_from_env}


def __getattr__(name: str):
    """GEMM, STAGE_ROWS, MIN_BLOCKS: what a TileConfig made now takes for gemm, stage_rows and
    min_blocks (WARPMB_GEMM, default "auto"; WARPMB_STAGE_ROWS, default 8; WARPMB_MIN_BLOCKS, default 1),
    read from the environment at each access, not at import. Set the fields of a TileConfig to build
    another variant; assigning these names changes nothing."""
    if name in _ENV_DEFAULTS:
        return _ENV_DEFAULTS[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    launch_draw_noise(_seed_array(seed, params.device), xi_out, params.device)


def warm_up_rollout(
    params: EnsembleMLPParams, task_name: str, path: str = "auto", tiling: TileConfig | None = None
) -> bool:
    """Compile (or load from Warp's kernel cache) every module ensemble_rollout launches for this
    network, task, path and tiling (None: TileConfig()), by running a 1 x 1 x 1 rollout; call it before
    timing or capturing. The first CUDA compile of a tiled variant takes minutes (tile_matmul code generation).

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

    Launches: tiled path 2 (rollout, reduce), plus L + 1 weight casts at fp16/bf16, fallback
    2 + T (L + 3) with L hidden layers; random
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
        assign_members(seed_arr, e, members, ws.counts, ws.slots, device)

    if ws.tiled:
        launch_tiled(params, ws, task_name, start, actions2, xi2, seed_arr, xi is None, obs2, obs_out is not None)
    else:
        launch_fallback(params, ws, task_id, start, actions2, xi2, seed_arr, xi is None, obs2, obs_out is not None)

    reduce_returns(
        ws.step_rewards,
        returns_out.reshape((n,)),
        member_returns_out.reshape((planes, n)) if member_returns_out is not None else None,
        rewards_out.reshape((n, t_steps)) if rewards_out is not None else None,
        device,
    )
