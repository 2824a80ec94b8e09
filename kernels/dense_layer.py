"""A dense layer whose accumulators live in registers: ``o = act(a @ W + b)`` for one block's rows, the
"register" GEMM of the fused rollout (kernels/rollout_fused.py, TileConfig.gemm = "register").

Warp's tile_matmul keeps its (rows x H) accumulator in shared memory and reads and writes it for every
(rows x chunk)(chunk x H) product; the fused rollout then holds an fp32 pre-activation tile beside the
activations, which at 64 rows leaves room for one block per SM (docs/performance.md). dense_layer
instead gives each thread a TM x TN block of outputs in registers for the whole reduction:

- the BD / 32 warps of a block (BD threads; on the CPU's one-lane blocks a single "warp" of one lane)
  are split into NW / WC row groups and WC column groups, WC chosen at compile time for the most
  multiply-adds per shared-memory read within a register budget: a thread holds TM x TN outputs, TM
  rows of its warp's row group (TM = ceil(rows / (NW / WC))) by TN = H / (32 WC) columns of its warp's
  column group, taken as TN / VEC contiguous runs of VEC (4 when TN % 4 == 0, else 1) so that a warp
  reads a weight row in 16-byte pieces and the activations as broadcasts, KS (4, or 2 when a thread
  holds more than 32 outputs) columns of them per read. Walker's 3x256 network: 64 rows on 256
  threads are 8 row groups of 8 x 8 outputs, 8 rows are 8 column groups of 8 x 1;
- the weights stream through a double buffer of two (CH x H) slices in shared memory: on CUDA
  (compute capability >= 8.0) slice c + 1 is copied with cp.async while slice c is multiplied; on
  the CPU and older GPUs the copy is a plain one. Weight rows past W's own (the zero padding of the
  input layer) read as 0;
- after the last slice every thread has read ``a``, so ``o`` may be the same tile as ``a`` (the hidden
  layers update the activations in place); biases are read from global memory once.

The products accumulate in fp32 whatever the storage type (fp32, or fp16/bf16 for mixed precision:
the operands are widened, as Warp's scalar GEMM does); ``o`` is written in its own type. Every thread
of the block must call it (it synchronizes the block at its start, per slice and at its end).

Shapes: a (rows, K) shared tile (row-major, K a multiple of 4), w (K_w, H) with K_w <= K, bias (H,),
buf (2 CH, H) shared tile of w's dtype (or a view of the first H columns of a wider one), o (rows, H)
shared tile; H a multiple of min(BD, 32). Activation codes as kernels.ensemble_mlp.ACTIVATION_CODES: 0
swish, 1 relu, 2 elu; and 3, none (the fused rollout's head: a @ W + b into an fp32 o).
"""

from __future__ import annotations

from typing import Any

import warp as wp

_SNIPPET = r"""
using TA = typename wp::remove_reference<decltype(a)>::type;
using TO = typename wp::remove_reference<decltype(o)>::type;
using TB = typename wp::remove_reference<decltype(buf)>::type;
using EA = typename TA::Type;
using EO = typename TO::Type;
using EW = typename TB::Type;
constexpr int ROWS = TA::Layout::Shape::dim(0);
constexpr int K = TA::Layout::Shape::dim(1);
constexpr int H = TO::Layout::Shape::dim(1);
constexpr int CH = TB::Layout::Shape::dim(0) / 2;
constexpr int SA = TA::Layout::Stride::dim(0);
constexpr int SO = TO::Layout::Stride::dim(0);
constexpr int SB = TB::Layout::Stride::dim(0);  // buf may be a view of a wider tile
static_assert(TA::Layout::Stride::dim(1) == 1 && TO::Layout::Stride::dim(1) == 1 && TB::Layout::Stride::dim(1) == 1,
              "row-major tiles");
static_assert(TO::Layout::Shape::dim(0) == ROWS, "a and o have the same rows");
static_assert(TB::Layout::Shape::dim(1) == H && TB::Layout::Shape::dim(0) == 2 * CH, "buf is (2 CH, H)");
static_assert(K % 4 == 0 && CH % 4 == 0, "K and CH are multiples of 4");
constexpr int BD = WP_TILE_BLOCK_DIM;
constexpr int NC = BD < 32 ? BD : 32;  // lanes of a warp
static_assert(BD % NC == 0 && H % NC == 0, "H is a multiple of the lanes of a warp");
constexpr int NW = BD / NC;  // warps, WC of them side by side along the columns
constexpr int WC = [] {  // the split with the most multiply-adds per shared-memory wavefront
    int best = 1;
    float best_score = -1.0f;
    for (int wc = 1; wc <= NW; ++wc) {
        if (NW % wc != 0 || H % (NC * wc) != 0) continue;
        const int tn = H / (NC * wc), tm = (ROWS + NW / wc - 1) / (NW / wc);
        if (4 * tm + tm * tn + tn > 112 && wc > 1) continue;  // registers: the A reads, accumulators, B reads
        const float score = static_cast<float>(tm * tn) / (0.25f * static_cast<float>(tm) + static_cast<float>(tn));
        if (score > best_score) { best = wc; best_score = score; }
    }
    return best;
}();
constexpr int TN = H / (NC * WC);
constexpr int TM = (ROWS + NW / WC - 1) / (NW / WC);
constexpr int VEC = TN % 4 == 0 ? 4 : 1;
constexpr int KS = TM * TN > 32 ? 2 : 4;  // activation columns per read (fewer where accumulators are many)
constexpr int NCH = (K + CH - 1) / CH;
constexpr int SEG = 16 / (int)sizeof(EW);  // weight entries per 16-byte copy
static_assert((CH * H) % SEG == 0 && H % SEG == 0, "16-byte weight copies");
constexpr bool F32 = sizeof(EA) == 4 && sizeof(EW) == 4;

const int tid = WP_TILE_THREAD_IDX;
const int lane = tid % NC;
const int group = (tid / NC) / WC;  // the warp's row group
const int col0 = ((tid / NC) % WC) * NC * TN;  // and its first column
const EA* __restrict__ ap = a.data.ptr;
EO* __restrict__ op = o.data.ptr;
EW* __restrict__ bp = buf.data.ptr;
const char* wbase = reinterpret_cast<const char*>(w.data);
const int w_rows = w.shape[0];
const int w_stride = w.strides[0];

int col[TN];
WP_PRAGMA_UNROLL
for (int j = 0; j < TN; ++j) col[j] = col0 + (j / VEC) * (NC * VEC) + lane * VEC + (j % VEC);
int arow[TM];  // rows this thread reads (clamped into the tile; rows past it are computed, not stored)
WP_PRAGMA_UNROLL
for (int i = 0; i < TM; ++i) {
    if constexpr (ROWS % (NW / WC) == 0) arow[i] = (group * TM + i) * SA;
    else arow[i] = (group * TM + i < ROWS ? group * TM + i : ROWS - 1) * SA;
}

float acc[TM][TN];
WP_PRAGMA_UNROLL
for (int j = 0; j < TN; ++j) {
    const float bj = static_cast<float>(bias.data[col[j]]);
    WP_PRAGMA_UNROLL
    for (int i = 0; i < TM; ++i) acc[i][j] = bj;
}

// Copy weight slice c into buffer c % 2, 16 bytes per thread at a time.
auto stage = [&](int c) {
    EW* dst = bp + (c % 2) * CH * SB;
    for (int s = tid; s < CH * H / SEG; s += BD) {
        const int e = s * SEG;
        const int kr = c * CH + e / H;
        const int se = (e / H) * SB + e % H;  // its place in the slice
        if (kr < w_rows) {
            const EW* src = reinterpret_cast<const EW*>(wbase + (long long)kr * w_stride) + e % H;
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
            const unsigned int d = static_cast<unsigned int>(__cvta_generic_to_shared(dst + se));
            asm volatile("cp.async.cg.shared.global [%0], [%1], 16;\n" ::"r"(d), "l"(src));
#else
            for (int u = 0; u < SEG; ++u) dst[se + u] = src[u];
#endif
        } else {
            for (int u = 0; u < SEG; ++u) dst[se + u] = EW(0.0f);
        }
    }
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
    asm volatile("cp.async.commit_group;\n" ::);
#endif
};

WP_TILE_SYNC();  // the block's last readers of buf and writers of a are done
stage(0);
for (int c = 0; c < NCH; ++c) {
    if (c + 1 < NCH) {
        stage(c + 1);
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
        asm volatile("cp.async.wait_group 1;\n" ::);
#endif
    } else {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
        asm volatile("cp.async.wait_group 0;\n" ::);
#endif
    }
    WP_TILE_SYNC();  // slice c is in buffer c % 2 for every thread
    const EW* wb = bp + (c % 2) * CH * SB;
    const int k0 = c * CH;
    WP_PRAGMA_NO_UNROLL
    for (int k = 0; k < CH; k += KS) {
        if (K % CH == 0 || k0 + k < K) {
            float av[TM][KS];
            WP_PRAGMA_UNROLL
            for (int i = 0; i < TM; ++i) {
#if defined(__CUDA_ARCH__)
                if constexpr (F32 && KS == 4) {
                    const float4 v = *reinterpret_cast<const float4*>(ap + arow[i] + k0 + k);
                    av[i][0] = v.x; av[i][1] = v.y; av[i][2] = v.z; av[i][3] = v.w;
                } else if constexpr (F32 && KS == 2) {
                    const float2 v = *reinterpret_cast<const float2*>(ap + arow[i] + k0 + k);
                    av[i][0] = v.x; av[i][1] = v.y;
                } else
#endif
                {
                    WP_PRAGMA_UNROLL
                    for (int u = 0; u < KS; ++u) av[i][u] = static_cast<float>(ap[arow[i] + k0 + k + u]);
                }
            }
            WP_PRAGMA_UNROLL
            for (int u = 0; u < KS; ++u) {
                float bv[TN];
#if defined(__CUDA_ARCH__)
                if constexpr (F32 && VEC == 4) {
                    WP_PRAGMA_UNROLL
                    for (int q = 0; q < TN / 4; ++q) {
                        const float4 v = *reinterpret_cast<const float4*>(wb + (k + u) * SB + col[4 * q]);
                        bv[4 * q] = v.x; bv[4 * q + 1] = v.y; bv[4 * q + 2] = v.z; bv[4 * q + 3] = v.w;
                    }
                } else
#endif
                {
                    WP_PRAGMA_UNROLL
                    for (int j = 0; j < TN; ++j) bv[j] = static_cast<float>(wb[(k + u) * SB + col[j]]);
                }
                WP_PRAGMA_UNROLL
                for (int i = 0; i < TM; ++i)
                    WP_PRAGMA_UNROLL
                    for (int j = 0; j < TN; ++j) acc[i][j] += av[i][u] * bv[j];
            }
        }
    }
    WP_TILE_SYNC();  // every thread is done with buffer c % 2 (and, after the last slice, with a)
}

WP_PRAGMA_UNROLL
for (int i = 0; i < TM; ++i) {
    const int r = group * TM + i;
    if (r < ROWS) {
        WP_PRAGMA_UNROLL
        for (int j = 0; j < TN; ++j) {
            float x = acc[i][j];
            if (activation == 0) x = x / (1.0f + wp::exp(-x));
            else if (activation == 1) x = x > 0.0f ? x : 0.0f;
            else if (activation == 2 && x <= 0.0f) x = wp::exp(x) - 1.0f;  // 3: none (the head)
            op[r * SO + col[j]] = EO(x);
        }
    }
}
WP_TILE_SYNC();
"""


NO_ACTIVATION = 3
"""dense_layer's activation code for a plain affine layer (the head), beside ACTIVATION_CODES'."""


@wp.func_native(_SNIPPET)
def dense_layer(a: Any, w: Any, bias: Any, buf: Any, o: Any, activation: int):
    """o = act(a @ w + bias) with register accumulators (see the module docstring for the shapes)."""
    ...


@wp.func_native(_SNIPPET)
def dense_head(a: Any, w: Any, bias: Any, buf: Any, o: Any, activation: int):
    """dense_layer under another name, for a call whose tiles differ from dense_layer's calls in a dtype
    (the fused rollout's fp32 head output after 16-bit hidden layers): Warp names the C++ overloads of a
    native function by the arguments other than tiles, so one function called with tiles of two dtypes
    and the same arrays would be defined twice under one name."""
    ...
