"""Ensemble of MLP dynamics models in plain torch: the reference the Warp kernels are tested against.

The model predicts the time derivative of the observation, and one step integrates it with explicit
Euler (Lutter et al. 2021, "Learning Dynamics Models for Model Predictive Agents"):

    x' = x + dt * f(x, u)                              deterministic head
    x' = x + dt * (mu(x, u) + sigma(x, u) * xi)        Gaussian head, xi ~ N(0, 1)

Every member has its own weights; members are evaluated together with one batched matmul per layer
over a leading ensemble axis, so every batched tensor has the shape (E, N, features), E members and
N rows per member.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

ACTIVATIONS: tuple[str, ...] = ("swish", "relu", "elu")
"""Allowed hidden activations: swish x * sigmoid(x), relu max(x, 0), elu (alpha = 1)."""

HEADS: tuple[str, ...] = ("deterministic", "gaussian")
"""Allowed output heads."""

STD_PARAMS: tuple[str, ...] = ("std", "log-std")
"""What the Gaussian head's raw std units are bounded as: the std itself (Hafner et al. 2019; warpmb's
default, every earlier result) or its logarithm (Chua et al. 2018, PETS); the paper allows either."""

HIDDEN_LAYERS_RANGE: tuple[int, int] = (2, 4)
"""Inclusive range of the number of hidden layers (the paper's networks are 2x128 ... 4x512)."""

HIDDEN_UNITS_RANGE: tuple[int, int] = (8, 2048)
"""Inclusive range of the width of every hidden layer (the paper uses 128-512; small nets for tests,
wide ones for the fixed-compute ablation)."""


LOW_PRECISION_DTYPES: dict[str, torch.dtype] = {"fp16": torch.float16, "bf16": torch.bfloat16}
"""Mixed precision: matmul inputs (weights, normalized inputs, activations) stored in these 16-bit
types, products accumulated in fp32 (the same rule as the Warp rollout's TileConfig.precision)."""

_FP32_OUT_BMM: dict[str, bool] = {}
"""Whether torch.bmm(..., out_dtype=torch.float32) runs on a device type (probed once)."""


def matmul_fp32_accumulate(h: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(E, N, K) @ (E, K, M) of 16-bit operands, accumulated and returned in fp32, (E, N, M).

    On CUDA torch.bmm(out_dtype=float32) (cuBLAS, fp32 accumulation); where that overload is missing
    (the CPU) the operands are widened to fp32 first, which computes the same products exactly."""
    kind = h.device.type
    if kind not in _FP32_OUT_BMM:
        try:
            one = torch.ones(1, 1, 1, dtype=h.dtype, device=h.device)
            torch.bmm(one, one, out_dtype=torch.float32)
            _FP32_OUT_BMM[kind] = True
        except (RuntimeError, NotImplementedError, TypeError):
            _FP32_OUT_BMM[kind] = False
    if _FP32_OUT_BMM[kind]:
        return torch.bmm(h, w, out_dtype=torch.float32)
    return torch.bmm(h.float(), w.float())


def _activate(x: torch.Tensor, name: str) -> torch.Tensor:
    if name == "swish":
        return F.silu(x)
    if name == "relu":
        return F.relu(x)
    return F.elu(x)  # alpha = 1


def _soft_clamp(raw: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """hi - S(hi - raw), then lo + S(. - lo): a soft clamp of raw into (lo, lo + S(hi - lo))."""
    return lo + F.softplus(hi - F.softplus(hi - raw) - lo)


def bound_std(raw: torch.Tensor, s_min: float, s_max: float, std_param: str = "std") -> torch.Tensor:
    """Softly bound a raw network output to a standard deviation in about [s_min, s_max].

    With S the softplus, S(z) = log(1 + exp(z)), and std_param "std":

        u     = s_max - S(s_max - raw)       soft upper bound: u < s_max
        sigma = s_min + S(u - s_min)         soft lower bound: sigma > s_min

    so s_min < sigma < s_min + S(s_max - s_min), which approaches s_max when s_max - s_min >> 1 and is
    never below s_min + log 2: an upper bound below ~0.7 is not reachable this way. The paper prints it
    as sigma_hat = s_min + S(s_max - s_min + S(s_max - sigma_hat)), which has a sign slip and refers to
    itself; the two nested softplus terms above are what it means.

    With std_param "log-std" raw is the log-std and the same two steps clamp it between log s_min and
    log s_max (mbrl-lib / PETS, Chua et al. 2018, clamp the log-variance so), sigma = exp(clamped):
    s_min < sigma < s_min * exp(S(log(s_max / s_min))), which is s_max + s_min, so any s_max > s_min
    is reachable.

    Args:
        raw: unbounded network output, any shape.
        s_min: lower bound, > 0.
        s_max: upper bound, > s_min.
        std_param: one of STD_PARAMS.

    Returns:
        sigma, same shape as raw, strictly greater than s_min.
    """
    if std_param == "std":
        return _soft_clamp(raw, s_min, s_max)
    if std_param == "log-std":
        return torch.exp(_soft_clamp(raw, math.log(s_min), math.log(s_max)))
    raise ValueError(f"std_param {std_param!r} is not known; allowed: {', '.join(STD_PARAMS)}")


def std_supremum(s_min: float, s_max: float, std_param: str = "std") -> float:
    """The least upper bound of bound_std(raw, s_min, s_max, std_param) over raw: s_min + S(s_max - s_min)
    for "std", s_min * exp(S(log(s_max / s_min))) = s_min + s_max for "log-std"."""
    if std_param == "log-std":
        return s_min + s_max
    return s_min + math.log1p(math.exp(s_max - s_min))


class EnsembleMLP(nn.Module):
    """E independent MLPs x' = x + dt * f(x, u), evaluated together by batched matmul.

    Layer l has weights of shape (E, in_l, out_l) and biases of shape (E, out_l), stored in the
    parameter lists ``weights`` and ``biases``. The input is the concatenation (obs, act) of width
    in_dim = obs_dim + act_dim, normalized as (z - in_mean) / in_std; the hidden layers apply the
    activation; the last layer is linear and has obs_dim units (deterministic head) or 2 * obs_dim
    units (Gaussian head: the first obs_dim are the mean, the last obs_dim the raw std). Outputs are
    in normalized units and are de-normalized as f = out * out_std + out_mean (mean) and
    sigma * out_std (std). All four normalization vectors are buffers (saved with the state dict).

    Args:
        obs_dim: observation width, >= 1.
        act_dim: action width, >= 1.
        ensemble_size: number of members E, >= 1.
        hidden_layers: number of hidden layers, in HIDDEN_LAYERS_RANGE (2 to 4).
        hidden_units: width of every hidden layer, in HIDDEN_UNITS_RANGE (8 to 2048).
        activation: one of ACTIVATIONS ("swish", "relu", "elu").
        head: one of HEADS ("deterministic", "gaussian").
        dt: model time step [s], > 0.
        s_min: lower std bound of the Gaussian head, in normalized output units, > 0.
        s_max: upper std bound of the Gaussian head, in normalized output units, > s_min.
        std_param: what the head's raw std units are, one of STD_PARAMS (see bound_std).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        ensemble_size: int = 5,
        hidden_layers: int = 2,
        hidden_units: int = 128,
        activation: str = "swish",
        head: str = "deterministic",
        dt: float = 0.01,
        s_min: float = 1e-3,
        s_max: float = 1.0,
        std_param: str = "std",
    ) -> None:
        super().__init__()
        _check_int("obs_dim", obs_dim, 1, None)
        _check_int("act_dim", act_dim, 1, None)
        _check_int("ensemble_size", ensemble_size, 1, None)
        _check_int("hidden_layers", hidden_layers, *HIDDEN_LAYERS_RANGE)
        _check_int("hidden_units", hidden_units, *HIDDEN_UNITS_RANGE)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {activation!r}")
        if head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {head!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a finite float > 0, got {dt!r}")
        if not (isinstance(s_min, (int, float)) and math.isfinite(s_min) and s_min > 0):
            raise ValueError(f"s_min must be a finite float > 0, got {s_min!r}")
        if not (isinstance(s_max, (int, float)) and math.isfinite(s_max) and s_max > s_min):
            raise ValueError(f"s_max must be a finite float > s_min = {s_min}, got {s_max!r}")
        if std_param not in STD_PARAMS:
            raise ValueError(f"std_param must be one of {STD_PARAMS}, got {std_param!r}")

        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.ensemble_size = ensemble_size
        self.hidden_layers = hidden_layers
        self.hidden_units = hidden_units
        self.activation = activation
        self.head = head
        self.dt = float(dt)
        self.s_min = float(s_min)
        self.s_max = float(s_max)
        self.std_param = std_param

        in_dim = obs_dim + act_dim
        out_units = obs_dim * (2 if head == "gaussian" else 1)
        widths = [in_dim] + [hidden_units] * hidden_layers + [out_units]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            # nn.Linear's default init, drawn independently for every member.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(ensemble_size, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(ensemble_size, fan_out).uniform_(-bound, bound)))

        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))
        self.register_buffer("out_mean", torch.zeros(obs_dim))
        self.register_buffer("out_std", torch.ones(obs_dim))

    @property
    def in_dim(self) -> int:
        """Input width obs_dim + act_dim."""
        return self.obs_dim + self.act_dim

    @property
    def gaussian(self) -> bool:
        """Whether the head is Gaussian."""
        return self.head == "gaussian"

    @torch.no_grad()
    def set_normalization(
        self, in_mean: torch.Tensor, in_std: torch.Tensor, out_mean: torch.Tensor, out_std: torch.Tensor
    ) -> None:
        """Copy normalization statistics into the buffers, in place (views of them stay valid).

        Args:
            in_mean, in_std: (in_dim,) statistics of the concatenated (obs, act); std > 0.
            out_mean, out_std: (obs_dim,) statistics of the derivative targets; std > 0.
        """
        for name, value, width in (
            ("in_mean", in_mean, self.in_dim),
            ("in_std", in_std, self.in_dim),
            ("out_mean", out_mean, self.obs_dim),
            ("out_std", out_std, self.obs_dim),
        ):
            value = torch.as_tensor(value)
            if value.shape != (width,):
                raise ValueError(f"{name} must have shape ({width},), got {tuple(value.shape)}")
            if name.endswith("std") and not bool(torch.all(value > 0)):
                raise ValueError(f"{name} must be > 0 everywhere, got min {float(value.min())}")
            getattr(self, name).copy_(value)

    def _check_batch(self, obs: torch.Tensor, act: torch.Tensor) -> None:
        e = self.ensemble_size
        if obs.ndim != 3 or obs.shape[0] != e or obs.shape[2] != self.obs_dim:
            raise ValueError(f"obs must have shape ({e}, N, {self.obs_dim}), got {tuple(obs.shape)}")
        if act.shape != (e, obs.shape[1], self.act_dim):
            raise ValueError(f"act must have shape ({e}, {obs.shape[1]}, {self.act_dim}), got {tuple(act.shape)}")

    def low_precision_weights(self, precision: str) -> tuple[torch.Tensor, ...]:
        """The weights rounded to LOW_PRECISION_DTYPES[precision] ("fp16" or "bf16"), detached copies
        of the same shapes, for forward(low_weights=...)."""
        if precision not in LOW_PRECISION_DTYPES:
            raise ValueError(f"precision={precision!r} has no 16-bit weights; allowed: {', '.join(LOW_PRECISION_DTYPES)}")
        return tuple(w.detach().to(LOW_PRECISION_DTYPES[precision]) for w in self.weights)

    def forward(self, obs: torch.Tensor, act: torch.Tensor,
                low_weights: tuple[torch.Tensor, ...] | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """De-normalized derivative prediction.

        Args:
            obs: (E, N, obs_dim) observations, member e sees obs[e].
            act: (E, N, act_dim) actions.
            low_weights: mixed precision: 16-bit copies of the weights (low_precision_weights); each
                layer's input is rounded to their dtype and multiplied with fp32 accumulation, the
                biases, activations and outputs stay fp32. None: fp32 throughout.

        Returns:
            mean: (E, N, obs_dim) f(x, u) (deterministic) or mu(x, u) (Gaussian), physical units / s.
            std: (E, N, obs_dim) sigma(x, u) for the Gaussian head, None for the deterministic head.
        """
        self._check_batch(obs, act)
        h = (torch.cat((obs, act), dim=-1) - self.in_mean) / self.in_std
        last = len(self.weights) - 1
        for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
            if low_weights is None:
                h = torch.baddbmm(b.unsqueeze(1), h, w)  # (E, N, out_l) = b + h @ w, per member
            else:
                lw = low_weights[layer]
                h = b.unsqueeze(1) + matmul_fp32_accumulate(h.to(lw.dtype), lw)
            if layer < last:
                h = _activate(h, self.activation)
        if not self.gaussian:
            return h * self.out_std + self.out_mean, None
        mean = h[..., : self.obs_dim] * self.out_std + self.out_mean
        std = bound_std(h[..., self.obs_dim :], self.s_min, self.s_max, self.std_param) * self.out_std
        return mean, std

    @torch.no_grad()
    def mean_model(self) -> "EnsembleMLP":
        """The deterministic ensemble x' = x + dt * mu(x, u) of this Gaussian one: the same weights with
        the head's std half dropped (a copy), so that every backend plans with the mean (xi = 0)."""
        if not self.gaussian:
            raise ValueError("mean_model() needs a Gaussian head; this ensemble is deterministic already")
        with torch.random.fork_rng(devices=[]):  # (its random init is overwritten: leave torch's RNG as it was)
            det = EnsembleMLP(self.obs_dim, self.act_dim, ensemble_size=self.ensemble_size,
                              hidden_layers=self.hidden_layers, hidden_units=self.hidden_units,
                              activation=self.activation, head="deterministic", dt=self.dt,
                              s_min=self.s_min, s_max=self.s_max, std_param=self.std_param).to(self.in_mean)
        for mine, theirs in ((det.weights, self.weights), (det.biases, self.biases)):
            for d, g in zip(mine[:-1], theirs[:-1]):
                d.copy_(g)
            mine[-1].copy_(theirs[-1][..., : self.obs_dim])
        det.set_normalization(self.in_mean, self.in_std, self.out_mean, self.out_std)
        return det

    def step(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        xi: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        low_weights: tuple[torch.Tensor, ...] | None = None,
    ) -> torch.Tensor:
        """One explicit Euler step of every member.

        Args:
            obs: (E, N, obs_dim) observations.
            act: (E, N, act_dim) actions.
            xi: (E, N, obs_dim) standard normal noise of the Gaussian head; drawn with ``generator``
                when None. Must be None for the deterministic head.
            generator: torch random generator used to draw xi when it is None.
            low_weights: mixed precision (see forward); None: fp32.

        Returns:
            next_obs: (E, N, obs_dim), x + dt * f (deterministic) or x + dt * (mu + sigma * xi).
        """
        mean, std = self(obs, act, low_weights)
        if std is None:
            if xi is not None:
                raise ValueError("xi must be None for the deterministic head")
            return obs + self.dt * mean
        if xi is None:
            xi = torch.randn(mean.shape, dtype=mean.dtype, device=mean.device, generator=generator)
        elif xi.shape != mean.shape:
            raise ValueError(f"xi must have shape {tuple(mean.shape)}, got {tuple(xi.shape)}")
        return obs + self.dt * (mean + std * xi)


def _check_int(name: str, value: int, low: int, high: int | None) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < low or (high is not None and value > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {allowed}, got {value}")


def paper_ensemble(task_name: str, device: torch.device | str = "cpu", kind: str = "det",
                   seed: int | None = 0) -> EnsembleMLP:
    """The paper's 5-member ``kind`` ("det" or "stoch") network for the task, randomly initialised from
    torch.manual_seed(seed) (None: the current RNG state), on ``device``; for timing and compiling."""
    from .config import paper_model  # noqa: PLC0415  (config and tasks are not needed to build a model)
    from .tasks import get_task  # noqa: PLC0415

    task = get_task(task_name)
    m = paper_model(task.domain, kind)
    if seed is not None:
        torch.manual_seed(seed)
    return EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=m.ensemble_size, hidden_layers=m.hidden_layers,
                       hidden_units=m.hidden_units, activation=m.activation, head=m.head, dt=m.dt).to(device)
