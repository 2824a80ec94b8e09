"""The tiled path of the fused rollout (kernels/rollout.py): one tiled launch for all T steps.

Block (e, k) owns ``rows`` slots of member e and keeps their state in shared memory for the whole
horizon; every step streams the member's weights through one (chunk, H) shared tile (two, double
buffered, with the register GEMM: kernels/dense_layer.py computes the hidden layers and, where few
columns are padding (register_head), the head from a copy of its weights padded to head_width columns),
and one lane per row scores the reward. _fused_kernel builds (and caches in _FUSED_KERNELS) one
kernel, in its own Warp module, per (task reward function, obs_dim, act_dim, width, depth, head, rows,
chunk, matmul precision, register cap, weight staging rows, register GEMM);
the scalar or cuBLASDx GEMM is an option of that module (_with_gemm). launch_tiled launches it;
compile_rollout_aot compiles it for a GPU without one.

Shapes: E members, B environments, N sequences, T steps, obs_dim D, act_dim A; planes = E (fixed
mode) or 1 (random mode).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import warp as wp

from . import init_warp
from .dense_layer import NO_ACTIVATION, dense_head, dense_layer
from .ensemble_mlp import EnsembleMLPParams, _activate, _det_update, _gauss_update, _normalize, _round_up
from .rewards import clamp_unit, task_reward_func
from .rollout_common import (
    _env_of,
    cast_weights,
    pad_head,
    _noise_key,
    _noise_of_key,
    _plane_row,
    _row_finite,
    _row_sequence,
    _step_seed,
)
from .rollout_tiling import (
    LOW_PRECISIONS,
    RolloutWorkspace,
    TileConfig,
    _stage_rows_from_env,
    check_rollout_tiled,
    gemm_for,
    head_width,
    input_chunk,
    register_head,
    stage_rows_for,
    storage_dtype,
)

wp.set_module_options({"enable_backward": False})

ACT_ROWS = 8
"""At most this many rows of the pre-activations are activated at a time (act_rows_for): a register tile
of (ACT_ROWS x H) per block instead of (rows x H), which spills less (docs/performance.md)."""


def act_rows_for(rows: int) -> int:
    """Rows activated at a time in a block of ``rows``: the largest divisor of rows <= ACT_ROWS."""
    return stage_rows_for(ACT_ROWS, rows)

_FUSED_KERNELS: dict[tuple, wp.Kernel] = {}
"""Built kernels by (reward_fn.key, D, A, H, depth, gaussian, rows, chunk, precision, max_registers,
staging rows of the hidden and of the input layer's chunks, register GEMM)."""


def _fused_kernel(
    reward_fn: wp.Function, d: int, a: int, h: int, depth: int, gaussian: bool, rows: int, chunk: int,
    precision: str = "fp32", max_registers: int | None = None, stage_rows: int | None = None,
    gemm: str | None = None,
) -> wp.Kernel:
    """The tiled rollout kernel of one network shape, task reward, tiling and matmul precision, with
    ``max_registers`` per thread (register_cap; None: no cap), staging weights ``stage_rows`` rows at a
    time (TileConfig.stage_rows; stage_rows_for makes it divide each chunk), matmuls by
    gemm_for(precision, gemm) (TileConfig.gemm; "register": the hidden layers by dense_layer, its own
    kernel of the cache, and the head too where register_head(O): it then reads weights
    (E, H, head_width(O)) and biases (E, head_width(O)); else the head by the scalar GEMM). None for
    stage_rows or gemm: the default a TileConfig made now takes (WARPMB_STAGE_ROWS, WARPMB_GEMM).

    Every matmul site calls ``wp.tile_matmul`` itself. A generic ``@wp.func`` wrapper (as before
    2026-12-16) compiles to one C++ template whose cuBLASDx GEMM Warp generates for the first call's
    shapes only: every layer then ran the input layer's GEMM, and the head's wrote past its tile (the
    illegal memory access of the TF32 rollout on the H100; the CPU's scalar GEMM hid it).
    tests/test_aot.py checks the CUDA source for one GEMM per shape.

    Warp's kernel cache and the ahead-of-time cubins (python -m warpmb.warmup --aot) are keyed by the kernel's
    source, comments included (its "(STAGE_ROWS)" notes name what is now TileConfig.stage_rows), and
    by the names ``_fused_kernel`` and ``_fused_rollout``, which make its key: edit them knowing that
    every cached variant then compiles again.
    """
    in_chunk = input_chunk(chunk)
    stage = _stage_rows_from_env() if stage_rows is None else stage_rows
    sub_h = stage_rows_for(stage, chunk)  # rows per staging tile of the (chunk x h) weight slices
    sub_in = stage_rows_for(stage, in_chunk)  # and of the input layer's (in_chunk x h) ones
    gemm = gemm_for(precision, gemm)
    reg = gemm == "register"  # the hidden layers by dense_layer
    module_gemm = "scalar" if reg else gemm  # what the module's tile_matmul sites use
    key = (reward_fn.key, d, a, h, depth, gaussian, rows, chunk, precision, max_registers, sub_h, sub_in, reg)
    if key in _FUSED_KERNELS:
        return _with_gemm(_FUSED_KERNELS[key], module_gemm)
    tf32 = precision == "tf32"  # a bool: Warp hashes no str constants
    low = precision in LOW_PRECISIONS  # matmul inputs in 16 bits, fp32 accumulation
    wdt = storage_dtype(precision)
    act_rows = act_rows_for(rows)
    in_pad = _round_up(d + a, in_chunk)
    buf_rows = 2 * chunk  # register GEMM: the double buffer of (chunk x h) weight slices
    out = 2 * d if gaussian else d
    reg_head = reg and register_head(out)  # the head by dense_layer too, from zero-padded weights
    head_out = head_width(out) if reg_head else out  # the head's columns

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
        w0_in: wp.array3d(dtype=wdt),
        b0_in: wp.array2d(dtype=float),
        w1_in: wp.array3d(dtype=wdt),
        b1_in: wp.array2d(dtype=float),
        w2_in: wp.array3d(dtype=wdt),
        b2_in: wp.array2d(dtype=float),
        w3_in: wp.array3d(dtype=wdt),
        b3_in: wp.array2d(dtype=float),
        w_head_in: wp.array3d(dtype=wdt),  # (E, H, head_out): padded when reg_head
        b_head_in: wp.array2d(dtype=float),  # (E, head_out)
        out_mean_in: wp.array(dtype=float),
        out_std_in: wp.array(dtype=float),
        n_particles: int,
        n_steps: int,
        random_mode: int,
        draw_noise: int,
        write_obs: int,
        task_param: float,
        activation: int,
        consts: wp.vec4,  # (dt, lo, hi, log_std): EnsembleMLPParams.clamp_bounds, .log_std
        n_in_chunks: int,  # run-time loop counts keep Warp from unrolling (and duplicating) tiles
        n_h_chunks: int,
        n_act_blocks: int,  # rows // act_rows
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
        x = wp.tile_zeros(shape=(rows, in_pad), dtype=wdt, storage="shared")  # zero padding stays 0
        m_obs = wp.tile_broadcast(wp.tile_load(in_mean_in, shape=d, offset=0), shape=(rows, d))
        s_obs = wp.tile_broadcast(wp.tile_load(in_std_in, shape=d, offset=0), shape=(rows, d))
        m_act = wp.tile_broadcast(wp.tile_load(in_mean_in, shape=a, offset=d), shape=(rows, a))
        s_act = wp.tile_broadcast(wp.tile_load(in_std_in, shape=a, offset=d), shape=(rows, a))
        o_mean = wp.tile_broadcast(wp.tile_load(out_mean_in, shape=d), shape=(rows, d))
        o_std = wp.tile_broadcast(wp.tile_load(out_std_in, shape=d), shape=(rows, d))
        if wp.static(not reg):  # (dense_layer reads the hidden biases itself)
            bias0 = wp.tile_broadcast(wp.tile_load(b0_in[e], shape=h), shape=(rows, h))
            bias1 = wp.tile_broadcast(wp.tile_load(b1_in[e], shape=h), shape=(rows, h))
            bias2 = wp.tile_broadcast(wp.tile_load(b2_in[e], shape=h), shape=(rows, h))
            bias3 = wp.tile_broadcast(wp.tile_load(b3_in[e], shape=h), shape=(rows, h))
        if wp.static(not reg_head):
            bias_head = wp.tile_broadcast(wp.tile_load(b_head_in[e], shape=out), shape=(rows, out))

        hid = wp.tile_zeros(shape=(rows, h), dtype=wdt, storage="shared")  # activations: the next matmul's input
        if wp.static(reg):
            w_buf = wp.tile_zeros(shape=(buf_rows, h), dtype=wdt, storage="shared")
            if wp.static(reg_head and head_out > h):  # the head's slices do not fit in the hidden layers' buffer
                w_head_buf = wp.tile_zeros(shape=(buf_rows, head_out), dtype=wdt, storage="shared")
            elif wp.static(reg_head):
                w_head_buf = wp.tile_view(w_buf, offset=(0, 0), shape=(buf_rows, head_out))
        else:
            acc = wp.tile_zeros(shape=(rows, h), dtype=float, storage="shared")  # pre-activations, fp32
            w_chunk = wp.tile_zeros(shape=(chunk, h), dtype=wdt, storage="shared")
            if wp.static(in_chunk != chunk):  # the narrow input layer streams in its own, smaller chunks
                w_in = wp.tile_zeros(shape=(in_chunk, h), dtype=wdt, storage="shared")
        acc_head = wp.tile_zeros(shape=(rows, head_out), dtype=float, storage="shared")
        if wp.static(not reg_head):
            w_head = wp.tile_zeros(shape=(chunk, out), dtype=wdt, storage="shared")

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
            if wp.static(low):  # the matmul inputs in 16 bits
                wp.tile_assign(x, wp.tile_astype(wp.tile_map(_normalize, obs, m_obs, s_obs), wdt), offset=(0, 0))
                wp.tile_assign(x, wp.tile_astype(wp.tile_map(_normalize, act, m_act, s_act), wdt), offset=(0, d))
            else:
                wp.tile_assign(x, wp.tile_map(_normalize, obs, m_obs, s_obs), offset=(0, 0))
                wp.tile_assign(x, wp.tile_map(_normalize, act, m_act, s_act), offset=(0, d))

            if wp.static(reg):  # each layer act(in @ W + b) with register accumulators, in place after layer 0
                dense_layer(x, w0_in[e], b0_in[e], w_buf, hid, activation)
                dense_layer(hid, w1_in[e], b1_in[e], w_buf, hid, activation)
                if wp.static(depth >= 3):
                    dense_layer(hid, w2_in[e], b2_in[e], w_buf, hid, activation)
                if wp.static(depth >= 4):
                    dense_layer(hid, w3_in[e], b3_in[e], w_buf, hid, activation)
            else:
                # Layer 0: x -> acc -> hid. Weight rows past in_dim read as 0 and meet the zero padding of x.
                wp.tile_assign(acc, bias0)
                for c in range(n_in_chunks):
                    if wp.static(in_chunk == chunk):
                        for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                            wp.tile_assign(w_chunk, wp.tile_load(w0_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                        if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                            wp.tile_matmul(wp.tile_view(x, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc, precision="tf32")
                        else:
                            wp.tile_matmul(wp.tile_view(x, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc)
                    else:
                        for r in range(in_chunk // sub_in):  # the slice sub_in rows at a time (STAGE_ROWS)
                            wp.tile_assign(w_in, wp.tile_load(w0_in[e], shape=(sub_in, h), offset=(c * in_chunk + r * sub_in, 0)), offset=(r * sub_in, 0))
                        if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                            wp.tile_matmul(wp.tile_view(x, offset=(0, c * in_chunk), shape=(rows, in_chunk)), w_in, acc, precision="tf32")
                        else:
                            wp.tile_matmul(wp.tile_view(x, offset=(0, c * in_chunk), shape=(rows, in_chunk)), w_in, acc)
                for q in range(n_act_blocks):  # act_rows rows at a time: a small register tile
                    pre = wp.tile_view(acc, offset=(q * act_rows, 0), shape=(act_rows, h))
                    if wp.static(low):
                        wp.tile_assign(hid, wp.tile_astype(wp.tile_map(_activate, pre, activation), wdt), offset=(q * act_rows, 0))
                    else:
                        wp.tile_assign(hid, wp.tile_map(_activate, pre, activation), offset=(q * act_rows, 0))

                # Layer 1: hid -> acc -> hid.
                wp.tile_assign(acc, bias1)
                for c in range(n_h_chunks):
                    for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                        wp.tile_assign(w_chunk, wp.tile_load(w1_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc)
                for q in range(n_act_blocks):  # act_rows rows at a time: a small register tile
                    pre = wp.tile_view(acc, offset=(q * act_rows, 0), shape=(act_rows, h))
                    if wp.static(low):
                        wp.tile_assign(hid, wp.tile_astype(wp.tile_map(_activate, pre, activation), wdt), offset=(q * act_rows, 0))
                    else:
                        wp.tile_assign(hid, wp.tile_map(_activate, pre, activation), offset=(q * act_rows, 0))

                if wp.static(depth >= 3):  # layer 2
                    wp.tile_assign(acc, bias2)
                    for c in range(n_h_chunks):
                        for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                            wp.tile_assign(w_chunk, wp.tile_load(w2_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                        if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                            wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc, precision="tf32")
                        else:
                            wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc)
                    for q in range(n_act_blocks):  # act_rows rows at a time: a small register tile
                        pre = wp.tile_view(acc, offset=(q * act_rows, 0), shape=(act_rows, h))
                        if wp.static(low):
                            wp.tile_assign(hid, wp.tile_astype(wp.tile_map(_activate, pre, activation), wdt), offset=(q * act_rows, 0))
                        else:
                            wp.tile_assign(hid, wp.tile_map(_activate, pre, activation), offset=(q * act_rows, 0))
                if wp.static(depth >= 4):  # layer 3
                    wp.tile_assign(acc, bias3)
                    for c in range(n_h_chunks):
                        for r in range(chunk // sub_h):  # the slice sub_h rows at a time (STAGE_ROWS)
                            wp.tile_assign(w_chunk, wp.tile_load(w3_in[e], shape=(sub_h, h), offset=(c * chunk + r * sub_h, 0)), offset=(r * sub_h, 0))
                        if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                            wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc, precision="tf32")
                        else:
                            wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_chunk, acc)
                    for q in range(n_act_blocks):  # act_rows rows at a time: a small register tile
                        pre = wp.tile_view(acc, offset=(q * act_rows, 0), shape=(act_rows, h))
                        if wp.static(low):
                            wp.tile_assign(hid, wp.tile_astype(wp.tile_map(_activate, pre, activation), wdt), offset=(q * act_rows, 0))
                        else:
                            wp.tile_assign(hid, wp.tile_map(_activate, pre, activation), offset=(q * act_rows, 0))

            # Head: hid -> acc_head.
            if wp.static(reg_head):
                dense_head(hid, w_head_in[e], b_head_in[e], w_head_buf, acc_head, NO_ACTIVATION)
            else:
                wp.tile_assign(acc_head, bias_head)
                for c in range(n_h_chunks):
                    wp.tile_assign(w_head, wp.tile_load(w_head_in[e], shape=(chunk, out), offset=(c * chunk, 0)))
                    if wp.static(tf32):  # each call site its own GEMM (see _fused_kernel)
                        wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head, precision="tf32")
                    else:
                        wp.tile_matmul(wp.tile_view(hid, offset=(0, c * chunk), shape=(rows, chunk)), w_head, acc_head)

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
    return _with_gemm(_fused_rollout, module_gemm)



def _with_gemm(kernel: wp.Kernel, gemm: str) -> wp.Kernel:
    """``kernel`` with its module's ``enable_mathdx_gemm`` option for ``gemm`` (gemm_for): True for
    "mathdx" (the module hash is the same as with Warp's default, None, which defers to
    wp.config.enable_mathdx_gemm), False for "scalar". Set on the module, not in the decorator, whose
    text is part of the module hash, and re-hashed when it changes: both GEMMs of one kernel share one
    module object, since Warp names a unique module by its source. A TileConfig's GEMM is meant to stay
    the process's: a switch reloads the module at the next launch (inside a CUDA graph capture, too)."""
    want = gemm == "mathdx"
    if kernel.module.options.get("enable_mathdx_gemm") != want:
        kernel.module.options["enable_mathdx_gemm"] = want
        kernel.module.mark_modified()
    return kernel


def _fused_kernel_for(params: EnsembleMLPParams, task_name: str, tiling: TileConfig) -> tuple[wp.Kernel, Any]:
    """The tiled rollout kernel of this network, task and tiling, and the task's reward parameter."""
    reward_fn, task_param = task_reward_func(task_name)
    kernel = _fused_kernel(reward_fn, params.obs_dim, params.act_dim, params.hidden_widths[0], len(params.hidden_widths),
                           params.gaussian, tiling.rows, tiling.chunk, tiling.precision, tiling.max_registers,
                           tiling.stage_rows, tiling.gemm)
    return kernel, task_param


def compile_rollout_aot(params: EnsembleMLPParams, task_name: str, tiling: TileConfig, arch: int,
                        use_ptx: bool = False) -> list[Path]:
    """Compile the tiled rollout of this network, task and tiling for CUDA architecture ``arch``
    without a GPU (NVRTC), into Warp's kernel cache, under the entry a launch with
    ``tiling.block_dim`` on such a GPU looks up; returns the files written (python -m warpmb.warmup --aot)."""
    init_warp()
    check_rollout_tiled(params, tiling, limit_bytes=1 << 30)  # the GPU's limit is checked at launch there
    module = _fused_kernel_for(params, task_name, tiling)[0].module
    previous = module.options["block_dim"]
    module.options["block_dim"] = tiling.block_dim  # compile_aot_module builds the module's default block_dim
    try:
        return [Path(f) for f in wp.compile_aot_module(module, arch=arch, use_ptx=use_ptx)]
    finally:
        module.options["block_dim"] = previous


def launch_tiled(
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
    """The whole horizon in one tiled launch, into ws.step_rewards (planes, T, N).

    Args:
        start: (B, D) start observations; actions2: (N, T A) actions.
        xi2: (E N, T D) given noise (read when not draw); seed_arr: (1,) int32 seed (read when draw).
        obs2: (planes N, T D) written with the predictions when write_obs.
    """
    tiling = ws.tiling
    h = params.hidden_widths[0]
    depth = len(params.hidden_widths)
    kernel, task_param = _fused_kernel_for(params, task_name, tiling)
    weights = params.weights
    if ws.low_weights is not None:  # fp16/bf16: this launch's weights, rounded from the fp32 ones now
        cast_weights(params.weights, ws.low_weights, params.device)
        weights = ws.low_weights
    w_head, b_head = weights[-1], params.biases[-1]
    if ws.head is not None:  # the register GEMM's head: this launch's head weights, padded with zero columns
        pad_head(w_head, b_head, *ws.head, params.device)
        w_head, b_head = ws.head
    hidden_w = list(weights[1:-1]) + [weights[1]] * (3 - (depth - 1))  # unread fillers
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
            weights[0],
            params.biases[0],
            hidden_w[0],
            hidden_b[0],
            hidden_w[1],
            hidden_b[1],
            hidden_w[2],
            hidden_b[2],
            w_head,
            b_head,
            params.out_mean,
            params.out_std,
            ws.n_particles,
            ws.n_steps,
            int(ws.member_mode == "random"),
            int(draw),
            int(write_obs),
            task_param,
            params.activation,
            wp.vec4(params.dt, *params.clamp_bounds, float(params.log_std)),
            _round_up(params.obs_dim + params.act_dim, input_chunk(tiling.chunk)) // input_chunk(tiling.chunk),
            h // tiling.chunk,
            tiling.rows // act_rows_for(tiling.rows),
        ],
        outputs=[ws.step_rewards, obs2],
        block_dim=tiling.block_dim,
        device=params.device,
    )
