"""One step of an MLP dynamics ensemble in Warp: the kernel twin of warpmb.ensemble.EnsembleMLP.

The network weights are Warp views that alias the torch parameters (wp.from_torch, zero-copy), so a
training step that updates the parameters in place is seen by the next launch without a copy.

ensemble_step / ensemble_forward launch once per layer, one thread per (member, row, output unit);
layer widths are read from the array shapes at run time, so every network shape shares one
compiled module. They are the simple path and the fallback of the fused horizon rollout in
kernels/rollout.py, which is the tiled path (weights streamed through shared memory; any horizon,
T = 1 included). The scalar helpers below the per-layer kernels are shared with it.

    x' = x + dt * f(x, u)                              deterministic head
    x' = x + dt * (mu(x, u) + sigma(x, u) * xi)        Gaussian head, xi ~ N(0, 1)

Shapes: E members, N rows per member, obs_dim D, act_dim A, hidden widths H_l.

Launches go to the current Warp stream of params.device; on CUDA, wrap calls in
wp.ScopedStream(wp.stream_from_torch()) so they order with torch's work on the same tensors.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import warp as wp

from . import init_warp

if TYPE_CHECKING:
    from warpmb.ensemble import EnsembleMLP

wp.set_module_options({"enable_backward": False})

ACTIVATION_CODES: dict[str, int] = {"swish": 0, "relu": 1, "elu": 2}
"""Run-time activation codes of the kernels, by the names warpmb.ensemble.ACTIVATIONS uses."""


@wp.func
def _activate(x: float, activation: int) -> float:
    if activation == 0:  # swish: x * sigmoid(x)
        return x / (1.0 + wp.exp(-x))
    if activation == 1:  # relu
        return wp.max(x, 0.0)
    if x > 0.0:  # elu, alpha = 1
        return x
    return wp.exp(x) - 1.0


@wp.func
def _softplus(x: float) -> float:
    # log(1 + exp(x)) without overflow.
    return wp.max(x, 0.0) + wp.log(1.0 + wp.exp(-wp.abs(x)))


@wp.func
def _soft_clamp(raw: float, lo: float, hi: float) -> float:
    # warpmb.ensemble._soft_clamp: soft upper bound hi, then soft lower bound lo
    return lo + _softplus(hi - _softplus(hi - raw) - lo)


@wp.func
def _bound_std(raw: float, lo: float, hi: float, log_std: int) -> float:
    # warpmb.ensemble.bound_std with (lo, hi) = EnsembleMLPParams.clamp_bounds: raw clamped as the std
    # (log_std 0) or as its logarithm (log_std 1; lo, hi are then log s_min, log s_max)
    c = _soft_clamp(raw, lo, hi)
    if log_std != 0:
        return wp.exp(c)
    return c


@wp.func
def _linear_unit(
    hidden: wp.array3d(dtype=float),
    weight: wp.array3d(dtype=float),
    bias: wp.array2d(dtype=float),
    e: int,
    n: int,
    j: int,
) -> float:
    acc = float(bias[e, j])
    for i in range(hidden.shape[2]):
        acc += hidden[e, n, i] * weight[e, i, j]
    return acc


@wp.func
def _head_unit(
    hidden: wp.array3d(dtype=float),
    weight: wp.array3d(dtype=float),
    bias: wp.array2d(dtype=float),
    out_mean: wp.array(dtype=float),
    out_std: wp.array(dtype=float),
    gaussian: int,
    lo: float,
    hi: float,
    e: int,
    n: int,
    j: int,
) -> wp.vec2:
    """De-normalized (mean, std) of output j; std is 0 for the deterministic head (gaussian 0; 1: the
    Gaussian head bounds the std, 2: its logarithm, EnsembleMLPParams.head_code)."""
    mean = _linear_unit(hidden, weight, bias, e, n, j) * out_std[j] + out_mean[j]
    std = float(0.0)
    if gaussian != 0:
        raw = _linear_unit(hidden, weight, bias, e, n, out_mean.shape[0] + j)
        std = _bound_std(raw, lo, hi, int(gaussian == 2)) * out_std[j]
    return wp.vec2(mean, std)


@wp.kernel
def _input_layer(
    # In:
    obs_in: wp.array3d(dtype=float),
    act_in: wp.array3d(dtype=float),
    in_mean_in: wp.array(dtype=float),
    in_std_in: wp.array(dtype=float),
    weight_in: wp.array3d(dtype=float),
    bias_in: wp.array2d(dtype=float),
    activation: int,
    # Out:
    hidden_out: wp.array3d(dtype=float),
):
    """First layer on the normalized concatenation (obs, act); launch dim (E, N, H_0)."""
    e, n, j = wp.tid()
    obs_dim = obs_in.shape[2]
    acc = float(bias_in[e, j])
    for i in range(obs_dim):
        acc += (obs_in[e, n, i] - in_mean_in[i]) / in_std_in[i] * weight_in[e, i, j]
    for i in range(act_in.shape[2]):
        k = obs_dim + i
        acc += (act_in[e, n, i] - in_mean_in[k]) / in_std_in[k] * weight_in[e, k, j]
    hidden_out[e, n, j] = _activate(acc, activation)


@wp.kernel
def _hidden_layer(
    # In:
    hidden_in: wp.array3d(dtype=float),
    weight_in: wp.array3d(dtype=float),
    bias_in: wp.array2d(dtype=float),
    activation: int,
    # Out:
    hidden_out: wp.array3d(dtype=float),
):
    """Hidden layer l >= 1; launch dim (E, N, H_l)."""
    e, n, j = wp.tid()
    hidden_out[e, n, j] = _activate(_linear_unit(hidden_in, weight_in, bias_in, e, n, j), activation)


@wp.kernel
def _head_forward(
    # In:
    hidden_in: wp.array3d(dtype=float),
    weight_in: wp.array3d(dtype=float),
    bias_in: wp.array2d(dtype=float),
    out_mean_in: wp.array(dtype=float),
    out_std_in: wp.array(dtype=float),
    gaussian: int,
    lo: float,
    hi: float,
    # Out:
    mean_out: wp.array3d(dtype=float),
    std_out: wp.array3d(dtype=float),
):
    """Linear output layer and de-normalization; launch dim (E, N, D)."""
    e, n, j = wp.tid()
    ms = _head_unit(hidden_in, weight_in, bias_in, out_mean_in, out_std_in, gaussian, lo, hi, e, n, j)
    mean_out[e, n, j] = ms[0]
    if gaussian != 0:
        std_out[e, n, j] = ms[1]


@wp.kernel
def _head_step(
    # In:
    hidden_in: wp.array3d(dtype=float),
    weight_in: wp.array3d(dtype=float),
    bias_in: wp.array2d(dtype=float),
    out_mean_in: wp.array(dtype=float),
    out_std_in: wp.array(dtype=float),
    obs_in: wp.array3d(dtype=float),
    xi_in: wp.array3d(dtype=float),
    seed_in: wp.array(dtype=wp.int32),
    gaussian: int,
    draw_noise: int,
    dt: float,
    lo: float,
    hi: float,
    # Out:
    next_obs_out: wp.array3d(dtype=float),
):
    """Output layer and Euler step; launch dim (E, N, D). xi from xi_in, or drawn when draw_noise."""
    e, n, j = wp.tid()
    ms = _head_unit(hidden_in, weight_in, bias_in, out_mean_in, out_std_in, gaussian, lo, hi, e, n, j)
    f = ms[0]
    if gaussian != 0:
        xi = float(0.0)
        if draw_noise != 0:
            state = wp.rand_init(seed_in[0], (e * obs_in.shape[1] + n) * obs_in.shape[2] + j)
            xi = wp.randn(state)
        else:
            xi = xi_in[e, n, j]
        f = f + ms[1] * xi
    next_obs_out[e, n, j] = obs_in[e, n, j] + dt * f


@dataclasses.dataclass(frozen=True)
class EnsembleMLPParams:
    """Warp views of an ensemble's parameters and the constants of its step.

    Attributes:
        weights: per layer, (E, in_l, out_l) float32; the last layer has D (deterministic) or 2 D
            (Gaussian: mean units then raw-std units) outputs.
        biases: per layer, (E, out_l) float32.
        in_mean, in_std: (D + A,) input normalization.
        out_mean, out_std: (D,) output de-normalization.
        activation: code from ACTIVATION_CODES.
        gaussian: whether the head is Gaussian.
        dt: model time step [s].
        s_min, s_max: std bounds of the Gaussian head, normalized units.
        std_param: what the Gaussian head's raw std units are (warpmb.ensemble.STD_PARAMS).
    """

    weights: tuple[wp.array, ...]
    biases: tuple[wp.array, ...]
    in_mean: wp.array
    in_std: wp.array
    out_mean: wp.array
    out_std: wp.array
    activation: int
    gaussian: bool
    dt: float
    s_min: float
    s_max: float
    std_param: str = "std"

    @property
    def head_code(self) -> int:
        """The kernels' head argument: 0 deterministic, 1 Gaussian bounding the std, 2 its logarithm."""
        return 0 if not self.gaussian else 2 if self.std_param == "log-std" else 1

    @property
    def clamp_bounds(self) -> tuple[float, float]:
        """The kernels' (lo, hi) of the soft clamp: (s_min, s_max), or their logarithms for the log-std head
        (taken here once, not per element)."""
        if self.std_param == "log-std":
            return math.log(self.s_min), math.log(self.s_max)
        return self.s_min, self.s_max

    @property
    def log_std(self) -> int:
        """1 where the Gaussian head bounds the log-std (the fused rollout's consts[3]), else 0."""
        return int(self.head_code == 2)

    @property
    def ensemble_size(self) -> int:
        return self.weights[0].shape[0]

    @property
    def obs_dim(self) -> int:
        return self.out_mean.shape[0]

    @property
    def act_dim(self) -> int:
        return self.in_mean.shape[0] - self.obs_dim

    @property
    def hidden_widths(self) -> tuple[int, ...]:
        return tuple(w.shape[2] for w in self.weights[:-1])

    @property
    def device(self) -> wp.Device:
        return self.weights[0].device


def params_from_torch(model: EnsembleMLP) -> EnsembleMLPParams:
    """Zero-copy Warp views of a warpmb.ensemble.EnsembleMLP's parameters and buffers.

    The views alias the tensors' storage: in-place updates (optimizer steps, set_normalization) are
    seen by later launches; rebinding a tensor (param.data = ...) or moving the model to another
    device is not, so call this again after either.
    """
    import torch  # noqa: PLC0415  (only this helper needs torch)

    init_warp()  # wp.from_torch needs an initialised runtime
    tensors = [*model.weights, *model.biases, model.in_mean, model.in_std, model.out_mean, model.out_std]
    for t in tensors:
        if t.dtype != torch.float32 or not t.is_contiguous():
            raise ValueError(f"model tensors must be contiguous float32, got {t.dtype} contiguous={t.is_contiguous()}")
    return EnsembleMLPParams(
        weights=tuple(wp.from_torch(w.detach()) for w in model.weights),
        biases=tuple(wp.from_torch(b.detach()) for b in model.biases),
        in_mean=wp.from_torch(model.in_mean.detach()),
        in_std=wp.from_torch(model.in_std.detach()),
        out_mean=wp.from_torch(model.out_mean.detach()),
        out_std=wp.from_torch(model.out_std.detach()),
        activation=ACTIVATION_CODES[model.activation],
        gaussian=model.head == "gaussian",
        dt=float(model.dt),
        s_min=float(model.s_min),
        s_max=float(model.s_max),
        std_param=model.std_param,
    )


def allocate_scratch(params: EnsembleMLPParams, n_rows: int) -> tuple[wp.array, ...]:
    """Hidden activation buffers for N = n_rows rows per member: one (E, N, H_l) array per hidden layer."""
    if n_rows < 1:
        raise ValueError(f"n_rows must be >= 1, got {n_rows}")
    return tuple(
        wp.empty((params.ensemble_size, n_rows, h), dtype=wp.float32, device=params.device)
        for h in params.hidden_widths
    )


def _check3(name: str, arr: wp.array, shape: tuple[int, int, int]) -> None:
    if arr.ndim != 3 or tuple(arr.shape) != shape or arr.dtype != wp.float32:
        raise ValueError(f"{name} must be a float32 array of shape {shape}, got {arr.dtype} {tuple(arr.shape)}")


def _hidden_forward(
    params: EnsembleMLPParams, obs: wp.array, act: wp.array, scratch: tuple[wp.array, ...] | None
) -> wp.array:
    """Launch the hidden layers; return the last hidden activation (E, N, H_last)."""
    e = params.ensemble_size
    n = obs.shape[1] if obs.ndim == 3 else -1
    _check3("obs", obs, (e, n, params.obs_dim))
    _check3("act", act, (e, n, params.act_dim))
    if scratch is None:
        scratch = allocate_scratch(params, n)
    if len(scratch) != len(params.hidden_widths):
        n_hidden = len(params.hidden_widths)
        raise ValueError(f"scratch must hold one array per hidden layer ({n_hidden}), got {len(scratch)}")
    for layer, h in enumerate(params.hidden_widths):
        _check3(f"scratch[{layer}]", scratch[layer], (e, n, h))
    device = params.device
    wp.launch(
        _input_layer,
        dim=(e, n, params.hidden_widths[0]),
        inputs=[obs, act, params.in_mean, params.in_std, params.weights[0], params.biases[0], params.activation],
        outputs=[scratch[0]],
        device=device,
    )
    for layer in range(1, len(params.hidden_widths)):
        wp.launch(
            _hidden_layer,
            dim=(e, n, params.hidden_widths[layer]),
            inputs=[scratch[layer - 1], params.weights[layer], params.biases[layer], params.activation],
            outputs=[scratch[layer]],
            device=device,
        )
    return scratch[-1]


def ensemble_forward(
    params: EnsembleMLPParams,
    obs: wp.array,
    act: wp.array,
    mean_out: wp.array,
    std_out: wp.array | None = None,
    scratch: tuple[wp.array, ...] | None = None,
) -> None:
    """De-normalized derivative prediction of every member, as EnsembleMLP.forward.

    Args:
        params: the ensemble (params_from_torch).
        obs: (E, N, D) observations.
        act: (E, N, A) actions.
        mean_out: (E, N, D) written with f(x, u) (deterministic) or mu(x, u) (Gaussian).
        std_out: (E, N, D) written with sigma(x, u); required for the Gaussian head, must be None
            for the deterministic head.
        scratch: hidden buffers from allocate_scratch(params, N); allocated per call when None.
    """
    if params.gaussian != (std_out is not None):
        raise ValueError("std_out is required for the Gaussian head and must be None for the deterministic head")
    hidden = _hidden_forward(params, obs, act, scratch)
    shape = (params.ensemble_size, obs.shape[1], params.obs_dim)
    _check3("mean_out", mean_out, shape)
    if std_out is not None:
        _check3("std_out", std_out, shape)
    wp.launch(
        _head_forward,
        dim=shape,
        inputs=[
            hidden,
            params.weights[-1],
            params.biases[-1],
            params.out_mean,
            params.out_std,
            params.head_code,
            *params.clamp_bounds,
        ],
        outputs=[mean_out, std_out],
        device=params.device,
    )


def ensemble_step(
    params: EnsembleMLPParams,
    obs: wp.array,
    act: wp.array,
    next_obs_out: wp.array,
    xi: wp.array | None = None,
    seed: int | wp.array | None = None,
    scratch: tuple[wp.array, ...] | None = None,
) -> None:
    """One explicit Euler step of every member, as EnsembleMLP.step.

    Args:
        params: the ensemble (params_from_torch).
        obs: (E, N, D) observations.
        act: (E, N, A) actions.
        next_obs_out: (E, N, D) written with x + dt * f, or x + dt * (mu + sigma * xi). It may be
            obs itself (thread (e, n, j) reads obs[e, n, j] only, before writing it).
        xi: (E, N, D) standard normal noise of the Gaussian head. Give either xi or seed for the
            Gaussian head; neither for the deterministic head.
        seed: when xi is None, draw xi in the kernel from wp.rand_init(seed, linear index). An int,
            or a (1,) int32 device array (update it in place between replays of a captured graph).
        scratch: hidden buffers from allocate_scratch(params, N); allocated per call when None.
    """
    if not params.gaussian and (xi is not None or seed is not None):
        raise ValueError("xi and seed must be None for the deterministic head")
    if params.gaussian and (xi is None) == (seed is None):
        raise ValueError("the Gaussian head needs exactly one of xi or seed")
    hidden = _hidden_forward(params, obs, act, scratch)
    shape = (params.ensemble_size, obs.shape[1], params.obs_dim)
    _check3("next_obs_out", next_obs_out, shape)
    if xi is not None:
        _check3("xi", xi, shape)
    seed_arr = None
    if seed is not None:
        if isinstance(seed, wp.array):
            if seed.shape != (1,) or seed.dtype != wp.int32:
                raise ValueError(f"seed array must be int32 of shape (1,), got {seed.dtype} {seed.shape}")
            seed_arr = seed
        else:
            seed_arr = wp.array([int(seed)], dtype=wp.int32, device=params.device)
    wp.launch(
        _head_step,
        dim=shape,
        inputs=[
            hidden,
            params.weights[-1],
            params.biases[-1],
            params.out_mean,
            params.out_std,
            obs,
            xi,
            seed_arr,
            params.head_code,
            int(seed_arr is not None),
            params.dt,
            *params.clamp_bounds,
        ],
        outputs=[next_obs_out],
        device=params.device,
    )


# ----------------------------------------------------------------------------------------------
# Scalar pieces and shared-memory accounting used by the tiled rollout (kernels/rollout.py).
# ----------------------------------------------------------------------------------------------

TILE_ALIGN_BYTES = 16
"""Warp rounds every shared tile up to this many bytes (tile_alignment in warp/native/tile.h)."""

CPU_SHARED_ARENA_BYTES = 256 * 1024
"""Warp's fixed CPU shared-memory arena (WP_MAX_CPU_SHARED); overflowing it aborts the process."""


@wp.func
def _normalize(x: float, mean: float, std: float) -> float:
    return (x - mean) / std


@wp.func
def _det_update(x: float, mu: float, out_std: float, out_mean: float, dt: float) -> float:
    return x + dt * (mu * out_std + out_mean)


@wp.func
def _gauss_update(x: float, mu: float, raw: float, out_std: float, out_mean: float, xi: float, c: wp.vec4) -> float:
    # c = (dt, lo, hi, log_std): EnsembleMLPParams.clamp_bounds and log_std
    sigma = _bound_std(raw, c[1], c[2], int(c[3]))
    return x + c[0] * ((mu * out_std + out_mean) + sigma * out_std * xi)


def _round_up(value: int, multiple: int) -> int:
    return (value + multiple - 1) // multiple * multiple


def _tile_bytes(*shape: int, itemsize: int = 4) -> int:
    """Shared bytes of a tile of ``shape`` with ``itemsize``-byte entries (4: float32), as Warp reserves them."""
    n = itemsize
    for s in shape:
        n *= s
    return _round_up(n, TILE_ALIGN_BYTES)


def shared_limit_bytes(device: wp.Device) -> int:
    """Shared memory a block may use: the CUDA opt-in maximum, or Warp's CPU arena."""
    return device.max_shared_memory_per_block if device.is_cuda else CPU_SHARED_ARENA_BYTES
