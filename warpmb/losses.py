"""The pieces of one training update: window sampling, input noise, the multi-step losses, the update.

The model (``warpmb.ensemble.EnsembleMLP``) predicts the derivative f(x, u) and steps
x' = x + dt * f(x, u). Every member draws its own minibatch of windows (``sample_windows``, uniform with
replacement), so every member sees its own minibatch order and composition; the members' different
initialisations come from ``EnsembleMLP``. The windows come from ``warpmb.data.step_windows`` (rows of
observations, a model step ``stride`` rows long); ``gather_windows`` cuts them out in one indexing op.

Per member e the loss of one minibatch of B windows of H model steps (x_0 ... x_H, u_0 ... u_{H-1}) is
(b the window, d the dimension, D dims):

  rollout      x^_0 = x_0,  x^_{i+1} = x^_i + dt * f(x^_i + n_i, u_i),  n_0 = lambda * L_D * omega,
               n_i = 0 for i > 0, omega ~ N(0, I) per window and member, L_D the Cholesky factor of the
               train split's observation covariance (the noise enters the network input of the first
               step only, the Euler step starts from the clean x_0, as the paper's equation writes it).

  det (default, the paper's variance-normalised MSE of the predicted next observation):
      L_e = 1/(H B D) sum_{i=1..H} sum_b sum_d (x_{i,d} - x^_{i,d})^2 / var_D[d]
      with var_D the per-dimension variance of the observations (train split). H = 1 is the 1-step
      loss (x^_1 - x_1 = dt * (f - Delta) with Delta = (x_1 - x_0) / dt).

  det --standardize (standardised derivative targets):
      L_e = 1/(H B D) sum_{i,b,d} (x_{i,d} - x^_{i,d})^2 / (dt * std_Delta[d])^2
      with std_Delta the per-dimension std of the derivative targets Delta. For H = 1 this is exactly
      the MSE of the standardised derivative, ((Delta - mu_Delta) - (f - mu_Delta))^2 / std_Delta^2;
      for H > 1 it measures the fed-back state error in the same units.

  stoch (Gaussian head, the 1-step negative log-likelihood with the softplus-bounded std):
      L_e = 1/(H B D) sum_{i,b,d} [ 0.5 z^2 + log(sigma / std_Delta) + 0.5 log(2 pi) ],
      z = (Delta^_i - mu) / sigma,  Delta^_i = (x_{i+1} - x^_i) / dt,  mu, sigma = model(x^_i + n_i, u_i),
      x^_{i+1} = x^_i + dt * mu (the mean is fed back). With H = 1 (the paper) this is the ordinary
      1-step NLL of Delta = (x_1 - x_0) / dt in the model's normalised output units (sigma / std_Delta
      is the bounded std of EnsembleMLP before de-normalisation); H > 1 is the NLL of each observed
      next observation given the fed-back mean.

  stoch --nll-beta BETA (beta-NLL, Seitzer et al., ICLR 2022; beyond the paper): each term of the NLL
      above weighted by sg[(sigma / std_Delta)^(2 beta)] (sg: no gradient through the weight). beta = 0
      is the NLL; at beta = 1 the mean's gradient is that of 0.5 ((Delta^_i - mu) / std_Delta)^2, as if
      the std were not there, so a dimension the head calls noise (std at its bound) is still fitted.

  The optimised quantity is sum_e L_e (each member's gradient is its own loss's); the history
  records the mean over members. With ``--schedule`` the horizon of update u (0-based) of U is
  h(u) = min(H, 1 + floor(H * u / U)): every horizon 1 ... H is trained for U / H updates, in order.
"""

from __future__ import annotations

import contextlib
import math

import torch

from .ensemble import EnsembleMLP


def sample_input_noise(chol: torch.Tensor, lam: float, shape: tuple[int, ...],
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """lambda * L_D * omega with omega ~ N(0, I): noise of covariance lambda^2 * L_D L_D^T = lambda^2 Sigma_D.

    Args:
      chol: (D, D) lower-triangular Cholesky factor L_D of the observation covariance.
      lam: noise amplitude lambda >= 0.
      shape: leading shape, e.g. (E, B).
      generator: torch generator on chol's device (or None for the global one).

    Returns:
      (*shape, D) noise, same dtype and device as chol.
    """
    d = chol.shape[-1]
    omega = torch.randn((*shape, d), generator=generator, dtype=chol.dtype, device=chol.device)
    return lam * omega @ chol.T


def horizon_at(update: int, horizon: int, updates: int, schedule: bool) -> int:
    """The multi-step horizon of update ``update`` (0-based) of ``updates``.

    Without schedule it is ``horizon``; with it h = min(H, 1 + floor(H * update / updates)), so the
    horizons 1, 2, ..., H each last updates / H updates, in order (linear growth from 1 to H).
    """
    if not schedule:
        return horizon
    return min(horizon, 1 + (horizon * update) // updates)


def sample_windows(n_episodes: int, n_steps: int, horizon: int, ensemble: int, batch: int,
                   generator: torch.Generator | None = None, *, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Independent uniform draws (with replacement) of windows per member, over every valid (episode, start).

    Args:
      n_episodes: N episodes; n_steps: K row steps per episode (K + 1 observation rows).
      horizon: H model steps per window, each ``stride`` rows (start t in [0, K - H * stride]).
      stride: rows per model step (warpmb.data.StepWindows.stride; 1 for episodes at the model step).

    Returns:
      episode (E, B) and start (E, B) int64 indices (CPU); member e trains on row e.
    """
    if n_steps < horizon * stride:
        raise ValueError(f"windows of {horizon} steps need episodes of >= {horizon} model steps, got "
                         f"{n_steps // stride}")
    ep = torch.randint(n_episodes, (ensemble, batch), generator=generator)
    t = torch.randint(n_steps - horizon * stride + 1, (ensemble, batch), generator=generator)
    return ep, t


def gather_windows(obs: torch.Tensor, act: torch.Tensor, episode: torch.Tensor, start: torch.Tensor,
                   horizon: int, stride: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """obs (N, R, D), act (N, R - stride, A), indices (E, B) -> windows (E, B, H+1, D) and (E, B, H, A):
    observation rows start + i * stride (i = 0 .. H) and the actions at rows start + i * stride (i < H)."""
    steps = torch.arange(horizon + 1, device=obs.device) * stride
    t = start[..., None] + steps
    return obs[episode[..., None], t], act[episode[..., None], t[..., :-1]]


def multistep_loss(model: EnsembleMLP, obs_w: torch.Tensor, act_w: torch.Tensor, *,
                   state_weight: torch.Tensor | None = None, noise: torch.Tensor | None = None,
                   nll_beta: float = 0.0) -> torch.Tensor:
    """Per-member loss over H fed-back steps (the module docstring gives the formulas).

    Args:
      model: the ensemble (E members, time step model.dt).
      obs_w: (E, B, H+1, D) observed windows; act_w: (E, B, H, A) their actions.
      state_weight: (D,) per-dimension weight of the squared state error for the deterministic head:
        1 / var_D (variance-normalised MSE) or 1 / (dt * std_Delta)^2 (standardised). Ignored by
        the Gaussian head (its NLL is in the model's normalised units).
      noise: (E, B, D) input noise added to the network input of the first step, or None.
      nll_beta: the Gaussian head's beta-NLL weight exponent (0: the NLL).

    Returns:
      (E,) mean over steps, windows and dimensions of each member's loss.
    """
    dt = model.dt
    h = act_w.shape[2]
    x = obs_w[:, :, 0]
    per_step = []
    for i in range(h):
        x_in = x + noise if (i == 0 and noise is not None) else x
        mean, std = model(x_in, act_w[:, :, i])
        target = obs_w[:, :, i + 1]
        if std is None:
            x = x + dt * mean
            err = (target - x).square()
            if state_weight is not None:
                err = err * state_weight
            per_step.append(err.mean(dim=(1, 2)))
        else:
            z = ((target - x) / dt - mean) / std
            std_n = std / model.out_std
            nll = 0.5 * z.square() + torch.log(std_n) + 0.5 * math.log(2 * math.pi)
            if nll_beta:
                nll = nll * std_n.detach().pow(2 * nll_beta)
            per_step.append(nll.mean(dim=(1, 2)))
            x = x + dt * mean
    return torch.stack(per_step).mean(0)


def gradient_update(model: EnsembleMLP, opt: torch.optim.Optimizer, obs: torch.Tensor, act: torch.Tensor,
                    episode: torch.Tensor, start: torch.Tensor, h: int, *, state_weight: torch.Tensor | None = None,
                    noise: torch.Tensor | None = None, nll_beta: float = 0.0, stride: int = 1,
                    loss_fn=None) -> torch.Tensor:
    """One update on the windows (episode, start) (E, B) of h model steps of obs (N, R, D) / act
    (N, R - stride, A) (gather_windows): the multi-step loss (``loss_fn``, default multistep_loss),
    backward, an optimizer step. Returns the (E,) per-member losses (detached)."""
    opt.zero_grad(set_to_none=True)
    obs_w, act_w = gather_windows(obs, act, episode, start, h, stride)
    loss_e = (loss_fn or multistep_loss)(model, obs_w, act_w, state_weight=state_weight, noise=noise,
                                         nll_beta=nll_beta)
    loss_e.sum().backward()
    opt.step()
    return loss_e.detach()


@contextlib.contextmanager
def undone_updates(model: torch.nn.Module, opt: torch.optim.Optimizer):
    """Puts the parameters and the optimizer's state back in place on exit, so updates made inside
    leave no trace (state created inside is reset to a fresh Adam state: step 0, zero moments). The
    tensors keep their identity, as a captured CUDA graph needs."""
    params = [p.detach().clone() for p in model.parameters()]
    state = {id(p): {k: v.clone() for k, v in opt.state[p].items()} if p in opt.state else None
             for p in model.parameters()}
    try:
        yield
    finally:
        with torch.no_grad():
            for p, saved in zip(model.parameters(), params):
                p.copy_(saved)
            for p in model.parameters():
                old = state[id(p)]
                for k, v in opt.state[p].items():
                    if not torch.is_tensor(v):
                        continue
                    if old is None:
                        v.zero_()
                    else:
                        v.copy_(old[k])


class GraphedUpdate:
    """One update (gather the windows, multi-step loss, backward, Adam step) replayed from a CUDA graph.

    The host then only draws the indices and noise (the same CPU random stream as the eager loop) and
    copies them into static device tensors, instead of launching ~10^3 small kernels per update. One
    graph for the current horizon (the schedule grows it; a new horizon replaces the graph). Capturing needs warm-up updates; they run on the
    current batch and are undone afterwards (parameters and Adam state restored in place), so the
    sequence of updates is the eager loop's. The optimizer must be Adam(capturable=True).

    Args:
      obs: (N, R, D) and act: (N, R - stride, A) training windows' rows on the CUDA device (gather_windows);
      e, b: members, batch; stride: rows per model step; loss_fn: as gradient_update's.
    """

    def __init__(self, model: EnsembleMLP, opt: torch.optim.Optimizer, obs: torch.Tensor, act: torch.Tensor,
                 state_weight: torch.Tensor | None, e: int, b: int, with_noise: bool, nll_beta: float = 0.0,
                 stride: int = 1, loss_fn=None):
        if obs.device.type != "cuda":
            raise ValueError(f"CUDA-graph training needs CUDA; the data is on {obs.device}")
        self.model, self.opt, self.obs, self.act, self.state_weight = model, opt, obs, act, state_weight
        self.nll_beta, self.stride, self.loss_fn = nll_beta, stride, loss_fn
        self.episode = torch.zeros((e, b), dtype=torch.long, device=obs.device)
        self.start = torch.zeros((e, b), dtype=torch.long, device=obs.device)
        self.noise = torch.zeros((e, b, obs.shape[-1]), device=obs.device) if with_noise else None
        self._graphs: dict[int, tuple[torch.cuda.CUDAGraph, torch.Tensor]] = {}

    def _update(self, h: int) -> torch.Tensor:
        return gradient_update(self.model, self.opt, self.obs, self.act, self.episode, self.start, h,
                               state_weight=self.state_weight, noise=self.noise, nll_beta=self.nll_beta,
                               stride=self.stride, loss_fn=self.loss_fn)

    def _capture(self, h: int) -> tuple[torch.cuda.CUDAGraph, torch.Tensor]:
        with undone_updates(self.model, self.opt):  # the warm-up updates leave no trace; capturing runs nothing
            side = torch.cuda.Stream(self.obs.device)
            side.wait_stream(torch.cuda.current_stream(self.obs.device))
            with torch.cuda.stream(side):
                for _ in range(3):
                    self._update(h)
            torch.cuda.current_stream(self.obs.device).wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            self.opt.zero_grad(set_to_none=True)  # backward in the capture then writes graph-owned grads
            with torch.cuda.graph(graph):
                loss = self._update(h)
        return graph, loss

    def __call__(self, h: int, episode: torch.Tensor, start: torch.Tensor,
                 noise: torch.Tensor | None) -> torch.Tensor:
        """Runs one update on windows (episode, start) (E, B) of h steps; returns the (E,) losses."""
        self.episode.copy_(episode, non_blocking=True)
        self.start.copy_(start, non_blocking=True)
        if self.noise is not None:
            self.noise.copy_(noise, non_blocking=True)
        if h not in self._graphs:
            self._graphs.clear()  # the horizon only grows (schedule): free the old graph's memory pool
            self._graphs[h] = self._capture(h)
        graph, loss = self._graphs[h]
        graph.replay()
        return loss.clone()
