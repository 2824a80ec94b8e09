"""kernels/dense_layer.py (the register GEMM of the fused rollout) against a plain torch layer, on Warp's
CPU device with CPU blocks of 1, 64 and 256 lanes: the thread layouts of the GPU's 256-thread blocks,
a row count that is no multiple of the row groups (the clamped reads), an input width that is no
multiple of the weight slice (a partial last slice), weight rows past W's own (read as 0), the hidden
layers' in-place update, every activation (and none, the head's), and the head's call: an fp32 output
after 16-bit inputs, its weight slices a view of a wider buffer.

Tolerances: fp32 1e-5 (dot products of <= 64 terms of magnitude ~1 summed in another order: ~1e-6
measured); fp16/bf16 storage: the reference rounds the same operands and the output to 16 bits, so
the two differ by at most one 16-bit step of the output where the fp32 sums round differently
(2^-10 and 2^-7 relative), checked as 1.5 steps of the output's magnitude.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
import warp as wp

from warpmb.kernels.dense_layer import NO_ACTIVATION, dense_head, dense_layer  # conftest.py sets the kernel cache and initialises Warp

ACTIVATIONS = {0: lambda z: z * torch.sigmoid(z), 1: torch.relu, 2: torch.nn.functional.elu, NO_ACTIVATION: lambda z: z}
TORCH_DTYPE = {wp.float32: torch.float32, wp.float16: torch.float16, wp.bfloat16: torch.bfloat16}


@functools.cache
def _kernel(rows: int, k: int, h: int, chunk: int, dtype, layers: int):
    """Launch dim (E, blocks); block (e, g) runs ``layers`` layers on rows g*rows.. of x with member e's
    weights: the first from x (rows, k), the others in place on the (rows, h) activations."""
    buf_rows = 2 * chunk

    @wp.kernel(enable_backward=False, module="unique")
    def run(x: wp.array2d(dtype=float), w0: wp.array3d(dtype=dtype), w1: wp.array3d(dtype=dtype),
            b: wp.array2d(dtype=float), activation: int, y: wp.array2d(dtype=float)):
        e, g = wp.tid()
        a = wp.tile_zeros(shape=(rows, k), dtype=dtype, storage="shared")
        wp.tile_assign(a, wp.tile_astype(wp.tile_load(x, shape=(rows, k), offset=(g * rows, 0)), dtype))
        buf = wp.tile_zeros(shape=(buf_rows, h), dtype=dtype, storage="shared")
        o = wp.tile_zeros(shape=(rows, h), dtype=dtype, storage="shared")
        dense_layer(a, w0[e], b[e], buf, o, activation)
        if wp.static(layers > 1):
            dense_layer(o, w1[e], b[e], buf, o, activation)
        wp.tile_store(y, wp.tile_astype(o, float), offset=(e * 2 * rows + g * rows, 0))

    return run


def _reference(x, w0, w1, b, activation, layers, tdt):
    """Operands and each layer's output rounded to the storage type, products summed in float64."""
    f = ACTIVATIONS[activation]
    r = lambda t: t.to(tdt).double()  # noqa: E731
    out = []
    for e in range(w0.shape[0]):
        a = f(r(x[:, :w0.shape[1]]) @ r(w0[e]) + b[e].double())
        a = r(a.float())
        if layers > 1:
            a = r(f(a @ r(w1[e]) + b[e].double()).float())
        out.append(a)
    return torch.cat(out).float()


# (rows, K, H, chunk, rows of W0, block_dim, layers): the walker-like shapes of auto's tilings, 5 rows in
# two row groups (clamped reads), K = 48 in 32-row slices (a partial last one), W0 shorter than K.
SHAPES = [
    (16, 32, 64, 16, 30, 64, 2),
    (8, 64, 64, 32, 64, 256, 2),
    (5, 32, 32, 8, 32, 64, 1),
    (8, 48, 64, 32, 40, 1, 1),
    (32, 32, 256, 16, 31, 256, 1),
]


CASES = [(s, wp.float32) for s in SHAPES] + [(SHAPES[0], wp.float16), (SHAPES[2], wp.bfloat16)]


@pytest.mark.parametrize("shape,dtype", CASES, ids=lambda v: "x".join(map(str, v)) if isinstance(v, tuple)
                         else {wp.float32: "fp32", wp.float16: "fp16", wp.bfloat16: "bf16"}[v])
def test_dense_layer_matches_torch(shape, dtype):
    rows, k, h, chunk, k_w, block_dim, layers = shape
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2 * rows, k, generator=g)
    x[:, k_w:] = 0.0  # the zero padding of the input layer
    w0 = torch.randn(2, k_w, h, generator=g) / k_w ** 0.5
    w1 = torch.randn(2, h, h, generator=g) / h ** 0.5
    b = torch.randn(2, h, generator=g) * 0.5
    tdt = TORCH_DTYPE[dtype]
    kernel = _kernel(rows, k, h, chunk, dtype, layers)
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = block_dim > 1
    try:
        for activation in ACTIVATIONS:
            y = wp.zeros((2 * 2 * rows, h), dtype=float, device="cpu")
            wp.launch_tiled(kernel, dim=(2, 2), inputs=[wp.from_torch(x), wp.from_torch(w0.to(tdt).contiguous()),
                            wp.from_torch(w1.to(tdt).contiguous()), wp.from_torch(b), activation],
                            outputs=[y], block_dim=block_dim, device="cpu")
            got = wp.to_torch(y).reshape(2, 2 * rows, h)
            ref = _reference(x, w0, w1, b, activation, layers, tdt).reshape(2, 2 * rows, h)
            if dtype == wp.float32:
                torch.testing.assert_close(got, ref, rtol=0.0, atol=1e-5)
            else:
                step = {wp.float16: 2.0 ** -10, wp.bfloat16: 2.0 ** -7}[dtype]
                assert bool(((got - ref).abs() <= 1.5 * step * ref.abs().clamp(min=2.0 ** -6)).all())
            assert float((got[0] - got[1]).abs().max()) > 0.1  # the members' weights are really used
    finally:
        wp.config.enable_cpu_blocks = previous


@functools.cache
def _head_kernel(rows: int, k: int, h: int, wide: int, chunk: int, dtype):
    """The fused rollout's head: a 16-bit (rows, k) input, the weight slices a (2 chunk, h) view of a
    (2 chunk, wide) buffer, an fp32 (rows, h) output (dense_head), after a dense_layer call on the same
    input (two native functions, tiles of two output dtypes, in one module)."""
    buf_rows = 2 * chunk

    @wp.kernel(enable_backward=False, module="unique")
    def run(x: wp.array2d(dtype=float), w: wp.array3d(dtype=dtype), w_wide: wp.array3d(dtype=dtype),
            b: wp.array2d(dtype=float), b_wide: wp.array2d(dtype=float), y: wp.array2d(dtype=float),
            y_wide: wp.array2d(dtype=float)):
        e = wp.tid()
        a = wp.tile_zeros(shape=(rows, k), dtype=dtype, storage="shared")
        wp.tile_assign(a, wp.tile_astype(wp.tile_load(x, shape=(rows, k)), dtype))
        buf = wp.tile_zeros(shape=(buf_rows, wide), dtype=dtype, storage="shared")
        o16 = wp.tile_zeros(shape=(rows, wide), dtype=dtype, storage="shared")
        dense_layer(a, w_wide[e], b_wide[e], buf, o16, 1)
        o = wp.tile_zeros(shape=(rows, h), dtype=float, storage="shared")
        dense_head(a, w[e], b[e], wp.tile_view(buf, offset=(0, 0), shape=(buf_rows, h)), o, NO_ACTIVATION)
        wp.tile_store(y, o, offset=(e * rows, 0))
        wp.tile_store(y_wide, wp.tile_astype(o16, float), offset=(e * rows, 0))

    return run


@pytest.mark.parametrize("dtype", [wp.float32, wp.float16], ids=["fp32", "fp16"])
@pytest.mark.parametrize("block_dim", [1, 64])
def test_dense_head_into_fp32_through_a_view_of_the_buffer(dtype, block_dim):
    rows, k, h, wide, chunk = 8, 64, 32, 96, 16
    g = torch.Generator().manual_seed(1)
    x = torch.randn(rows, k, generator=g)
    w = torch.randn(2, k, h, generator=g) / k ** 0.5
    w_wide = torch.randn(2, k, wide, generator=g) / k ** 0.5
    b, b_wide = torch.randn(2, h, generator=g), torch.randn(2, wide, generator=g)
    tdt = TORCH_DTYPE[dtype]
    y = wp.zeros((2 * rows, h), dtype=float, device="cpu")
    y_wide = wp.zeros((2 * rows, wide), dtype=float, device="cpu")
    previous = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = block_dim > 1
    try:
        wp.launch_tiled(_head_kernel(rows, k, h, wide, chunk, dtype), dim=(2,),
                        inputs=[wp.from_torch(x), wp.from_torch(w.to(tdt).contiguous()),
                                wp.from_torch(w_wide.to(tdt).contiguous()), wp.from_torch(b), wp.from_torch(b_wide)],
                        outputs=[y, y_wide], block_dim=block_dim, device="cpu")
    finally:
        wp.config.enable_cpu_blocks = previous
    xr = x.to(tdt).double()
    ref = torch.stack([xr @ w[e].to(tdt).double() + b[e].double() for e in range(2)]).reshape(2 * rows, h)
    # fp32 output of 16-bit operands: only the summation order differs (no output rounding)
    torch.testing.assert_close(wp.to_torch(y), ref.float(), rtol=0.0, atol=1e-5)
    ref_wide = torch.stack([torch.relu(xr @ w_wide[e].to(tdt).double() + b_wide[e].double()) for e in range(2)])
    step = {wp.float32: 1e-6, wp.float16: 2.0 ** -10}[dtype]
    got_wide = wp.to_torch(y_wide).reshape(2, rows, wide)
    assert bool(((got_wide - ref_wide.float()).abs() <= 1.5 * step * ref_wide.float().abs().clamp(min=1.0)).all())
