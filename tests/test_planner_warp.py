"""WarpCEMPlanner (the planning step as Warp launches / one graph) against CEMPlanner, on Warp's CPU.

Both planners get the same standard normals (CEMPlanner through a subclass whose sample() maps them
with colored_noise_matrix, WarpCEMPlanner through set_normals), so they must pick the same elites,
plans, means and stds; the remaining differences are float32 summation order (interpolation by a
float32 matrix vs. float64 positions, a matmul vs. a loop): SAME_TOL.
"""

import numpy as np
import pytest
import torch
import warp as wp

from warpmb.backends.learned_warp import WarpEnsembleDynamics
from warpmb.backends.protocol import Rollout, StartStates
from warpmb.colored_noise import colored_noise, colored_noise_matrix
from warpmb.config import PlannerConfig
from warpmb.ensemble import EnsembleMLP
from warpmb.kernels import cem
from warpmb.planner import CEMPlanner
from warpmb.planner_warp import WarpCEMPlanner
from warpmb.tasks import get_task

from .test_planner import _QuadraticDynamics as _Quadratic

SAME_TOL = dict(rtol=1e-5, atol=1e-5)  # the same choices, float32 summation order apart


def lag1_autocorr(x: torch.Tensor) -> float:
    return float((x[..., 1:] * x[..., :-1]).mean() / (x * x).mean())


# ------------------------------------------------------------------------------ colored_noise_matrix
@pytest.mark.parametrize("n", [1, 2, 7, 10, 19, 63, 64])
@pytest.mark.parametrize("beta", [0.0, 1.5, 3.0])
def test_noise_matrix_is_the_irfft_construction(n, beta):
    m = colored_noise_matrix(n, beta)
    assert m.shape == (n, n) and m.dtype == torch.float64
    y = colored_noise((5, n), beta, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    if n == 1:
        z = torch.randn(5, 1, generator=g, dtype=torch.float64)
    else:  # colored_noise draws the real parts, then the imaginary parts; DC / Nyquist imaginary unused
        k = n // 2 + 1
        re = torch.randn(5, k, generator=g, dtype=torch.float64)
        im = torch.randn(5, k, generator=g, dtype=torch.float64)
        z = torch.cat([re, im[:, 1:k - 1 if n % 2 == 0 else k]], 1)
    torch.testing.assert_close(z @ m.T, y, rtol=0, atol=1e-12)
    torch.testing.assert_close((m * m).sum(1), torch.ones(n, dtype=torch.float64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [10, 19])
def test_noise_matrix_statistics(n):
    g = torch.Generator().manual_seed(0)
    corr = []
    for beta in (0.0, 1.0, 2.0, 3.0):
        x = torch.randn(20000, n, generator=g, dtype=torch.float64) @ colored_noise_matrix(n, beta).T
        assert abs(float(x.mean())) < 0.05
        assert abs(float(x.var()) - 1.0) < 0.08
        corr.append(lag1_autocorr(x))
    assert abs(corr[0]) < 0.05
    assert all(b > a for a, b in zip(corr, corr[1:])), corr


# ------------------------------------------------------------------------------ the device sampler
def _sample(mean, std, lo, hi, p, beta, seed=0, include_mean=False):
    b, n_cp, a = mean.shape
    out = torch.zeros(b, p, n_cp, a)
    noise_map = colored_noise_matrix(n_cp, beta).float()
    seed_arr = torch.tensor([seed], dtype=torch.int32)
    cem.sample_control_points(wp.from_torch(mean), wp.from_torch(std), wp.from_torch(noise_map),
                              wp.from_torch(seed_arr), wp.from_torch(lo), wp.from_torch(hi), wp.from_torch(out),
                              include_mean=include_mean)
    return out


def test_device_sampler_statistics_clipping_and_include_mean():
    n_cp, a, p = 10, 2, 4000
    mean = torch.tensor([[0.3, -0.2]]).repeat(2, n_cp, 1)
    mean[1] += 1.0
    std = torch.tensor([[0.5, 0.1]]).repeat(2, n_cp, 1)
    wide = torch.full((a,), 100.0)
    x = _sample(mean, std, -wide, wide, p, beta=2.0, seed=5)
    # 4000 x 10 samples per (env, action): standard error of the mean <= 0.5 / 63 (correlated in time)
    torch.testing.assert_close(x.mean((1, 2)), mean[:, 0], rtol=0, atol=0.05)
    torch.testing.assert_close(x.std((1, 2)), std[:, 0], rtol=0.06, atol=0)
    z = (x - mean[:, None]) / std[:, None]  # (B, P, n_cp, A) unit colored noise over c
    assert lag1_autocorr(z.transpose(-1, -2)) > 0.5  # beta = 2 is smooth along the control points
    white = (_sample(mean, std, -wide, wide, p, beta=0.0, seed=5) - mean[:, None]) / std[:, None]
    assert abs(lag1_autocorr(white.transpose(-1, -2))) < 0.05
    # the same seed draws the same numbers, another seed others
    torch.testing.assert_close(_sample(mean, std, -wide, wide, p, 2.0, seed=5), x, rtol=0, atol=0)
    assert not torch.equal(_sample(mean, std, -wide, wide, p, 2.0, seed=6), x)
    # clipping to the bounds, not truncation: a share of the samples sits on them
    lo, hi = torch.tensor([0.0, -0.25]), torch.tensor([0.6, 0.0])
    c = _sample(mean, std, lo, hi, p, beta=2.0, seed=5, include_mean=True)
    assert bool((c >= lo).all() and (c <= hi).all())
    assert float((c[0, :, :, 0] == 0.6).float().mean()) > 0.1
    torch.testing.assert_close(c[:, 1:], torch.minimum(torch.maximum(x[:, 1:], lo), hi), rtol=0, atol=0)
    torch.testing.assert_close(c[:, 0], torch.minimum(torch.maximum(mean, lo), hi), rtol=0, atol=0)


def test_advance_seed_and_mask_returns():
    seed = torch.tensor([7], dtype=torch.int32)
    cem.advance_seed(wp.from_torch(seed))
    assert seed.item() == 8
    r = torch.tensor([[1.0, float("nan"), float("inf"), -2.0], [float("-inf"), 0.0, 1.0, 2.0]])
    masked, n_div = torch.zeros_like(r), torch.tensor([1, 0], dtype=torch.int32)
    cem.mask_returns(wp.from_torch(r), wp.from_torch(masked), wp.from_torch(n_div))
    assert n_div.tolist() == [3, 1]
    expected = torch.where(torch.isfinite(r), r, torch.full_like(r, -torch.inf))
    torch.testing.assert_close(masked, expected)


# ------------------------------------------------------------------------------ both planners
class _InjectedCEM(CEMPlanner):
    """CEMPlanner whose sample() maps given standard normals (iteration by iteration) with the noise
    matrix, and records what it sampled."""

    def __init__(self, *args, normals, **kwargs):
        super().__init__(*args, **kwargs)
        self.normals = list(normals)
        self.noise_map = colored_noise_matrix(self.cfg.n_control_points, self.cfg.beta).float()
        self.samples = []

    def sample(self, mean, std):
        noise = (self.normals.pop(0) @ self.noise_map.T).transpose(-1, -2)  # (B, P, n_cp, A)
        cps = mean[:, None] + std[:, None] * noise
        if self.cfg.include_mean:
            cps[:, 0] = mean
        cps = torch.maximum(torch.minimum(cps, self.high), self.low)
        self.samples.append(cps)
        return cps


class _Recorder:
    """Passes rollouts through and records the returns the planner ranks (to rebuild the reference's
    elites and std): the mean return, less ``lam`` times the members' std (torch's formula)."""

    def __init__(self, dyn, lam=0.0):
        self.dyn, self.plan_dt, self.lam, self.returns, self.unpenalized = dyn, dyn.plan_dt, lam, [], []

    def rollout(self, start, actions, *, need_obs=False):
        out = self.dyn.rollout(start, actions, need_obs=need_obs)
        ret = out.rewards.sum(-1)
        self.unpenalized.append(ret)
        if self.lam:
            ret = ret - self.lam * out.member_returns.std(0, unbiased=False)
        self.returns.append(ret)
        return out


class _QuadraticDynamics(_Quadratic):
    """test_planner's toy (reward -(a - target)^2, sequence 3 NaN); also sequence 5 of env 0 is +inf."""

    def rollout(self, start, actions, *, need_obs=False):
        r = super().rollout(start, actions).rewards
        r[0, 5] = float("inf")
        return Rollout(rewards=r)


def _reference_elites_and_std(cfg, ref, rec, b):
    """The last iteration's elite sets and the final std, from what the reference sampled."""
    std = torch.full_like(ref.samples[0][:, 0], cfg.sigma)
    for cps, ret in zip(ref.samples, rec.returns):
        ret = torch.where(torch.isfinite(ret), ret, torch.full_like(ret, -torch.inf))
        idx = torch.topk(ret, cfg.n_elites, dim=1).indices
        elites = cps[torch.arange(b)[:, None], idx]
        a = cfg.momentum
        std = torch.clamp(a * std + (1 - a) * elites.std(1, unbiased=False), min=cfg.std_floor)
    return idx, std


def _compare(cfg, dyn, start, b, bounds, graph=False, n_plans=1, shift=None, protocol=False):
    """Plans n_plans times with both planners on the same normals; returns the last results.
    ``protocol``: WarpCEMPlanner calls ``dyn`` through the protocol too (not its all-Warp path)."""
    low, high = bounds
    normals_all = [torch.randn(cfg.n_iterations, b, cfg.n_particles, len(low), cfg.n_control_points,
                               generator=torch.Generator().manual_seed(11 + i)) for i in range(n_plans)]
    ref = _InjectedCEM(cfg, low, high, n_envs=b, normals=[z for zs in normals_all for z in zs])
    warp_planner = WarpCEMPlanner(cfg, low, high, n_envs=b, graph=graph)
    for i in range(n_plans):
        rec = _Recorder(dyn, cfg.disagreement_penalty)
        ref.samples.clear()
        want = ref.plan(rec, start)
        warp_planner.set_normals(normals_all[i])
        got = warp_planner.plan(_Recorder(dyn) if protocol else dyn, start)
        for field in ("actions", "control_points", "expected_return", "expected_rewards"):
            torch.testing.assert_close(getattr(got, field), getattr(want, field), **SAME_TOL, msg=f"plan {i} {field}")
        assert torch.equal(got.n_diverged, want.n_diverged)
        assert got.n_diverged.dtype == torch.long
        torch.testing.assert_close(warp_planner.mean, ref.mean, **SAME_TOL)
        idx, std = _reference_elites_and_std(cfg, ref, rec, b)
        assert torch.equal(warp_planner.elites.long().sort(1).values, idx.sort(1).values), f"plan {i} elites"
        torch.testing.assert_close(warp_planner.std, std, **SAME_TOL)
        if cfg.disagreement_penalty:  # the penalty changed the ranking, so ignoring it would fail above
            assert any(not torch.equal(torch.topk(r, cfg.n_elites, dim=1).indices.sort(1).values,
                                       torch.topk(u, cfg.n_elites, dim=1).indices.sort(1).values)
                       for r, u in zip(rec.returns, rec.unpenalized))
        if shift is not None:
            ref.shift(shift)
            warp_planner.shift(shift)
    return got, warp_planner


@pytest.mark.parametrize("execute", ["argmax", "mean"])
def test_same_choices_as_cem_planner_on_a_toy_dynamics(execute):
    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.02, n_particles=64, n_iterations=3, n_elites=8,
                        sigma=0.5, beta=1.0, execute=execute, momentum=0.3, std_floor=0.05)
    b = 3
    start = StartStates(torch.zeros(b, 1), np.zeros((b, 1)), np.zeros((b, 1)))
    got, planner = _compare(cfg, _QuadraticDynamics(0.6), start, b, (np.array([-1.0]), np.array([1.0])),
                            n_plans=2, shift=0.01)
    # diverged sequences are counted and never chosen: 3 (NaN, every env) and 5 (+inf, env 0)
    assert got.n_diverged.tolist() == [2 * cfg.n_iterations, cfg.n_iterations, cfg.n_iterations]
    elites = planner.elites.tolist()
    assert all(3 not in e for e in elites) and 5 not in elites[0]
    assert torch.isfinite(got.expected_return).all()


def _tiny_cartpole(member_mode="fixed"):
    task = get_task("cartpole-swingup")
    torch.manual_seed(0)
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=2, hidden_layers=2, hidden_units=16,
                        activation="swish", head="deterministic", dt=0.01)
    return task, WarpEnsembleDynamics(model, task, member_mode)


@pytest.mark.parametrize("graph", [False, True])
def test_same_choices_as_cem_planner_on_a_warp_ensemble(graph):
    """The all-Warp path (and its graph, captured and replayed on Warp's CPU device) against
    CEMPlanner calling the same dynamics through the protocol."""
    task, dyn = _tiny_cartpole()
    cfg = PlannerConfig(horizon=0.2, plan_dt=0.01, cp_dt=0.05, n_particles=32, n_iterations=2, n_elites=4,
                        sigma=0.5, beta=2.0, momentum=0.1)
    b = 2
    obs = torch.randn(b, task.obs_dim, generator=torch.Generator().manual_seed(0))
    start = StartStates(obs, np.zeros((b, 1)), np.zeros((b, 1)))
    _, planner = _compare(cfg, dyn, start, b, task.action_bounds, graph=graph, n_plans=3, shift=0.01)
    entry = planner._rollouts[id(dyn)]
    assert (entry.graph is not None) == graph


def test_penalize_disagreement_matches_torch():
    g = torch.Generator().manual_seed(2)
    member = torch.randn(5, 3, 7, generator=g) * 4
    member[2, 1, 4] = float("nan")
    returns = member.mean(0) + 0.25
    want = returns - 0.7 * member.std(0, unbiased=False)
    cem.penalize_disagreement(wp.from_torch(member), 0.7, wp.from_torch(returns))
    torch.testing.assert_close(returns, want, rtol=1e-6, atol=1e-5, equal_nan=True)
    assert torch.isnan(returns[1, 4])  # a diverged member makes the sequence diverge (masked later)
    with pytest.raises(ValueError, match=r"returns must be .*\(3, 7\)"):
        cem.penalize_disagreement(wp.from_torch(member), 0.7, wp.from_torch(torch.zeros(3, 6)))
    with pytest.raises(ValueError, match="lam=-1.0 must be finite and >= 0"):
        cem.penalize_disagreement(wp.from_torch(member), -1.0, wp.from_torch(returns))


@pytest.mark.parametrize("path", ["warp", "warp-graph", "protocol"])
def test_same_choices_as_cem_planner_with_a_disagreement_penalty(path):
    """Ranking by mean - lambda * std of the members' returns: the all-Warp path (eager and graphed)
    and WarpCEMPlanner's protocol path pick what CEMPlanner picks with torch's std."""
    task, dyn = _tiny_cartpole()
    cfg = PlannerConfig(horizon=0.2, plan_dt=0.01, cp_dt=0.05, n_particles=32, n_iterations=2, n_elites=4,
                        sigma=0.5, beta=2.0, momentum=0.1, disagreement_penalty=20.0)
    b = 2
    obs = torch.randn(b, task.obs_dim, generator=torch.Generator().manual_seed(0))
    start = StartStates(obs, np.zeros((b, 1)), np.zeros((b, 1)))
    _compare(cfg, dyn, start, b, task.action_bounds, graph=path == "warp-graph", n_plans=2, shift=0.01,
             protocol=path == "protocol")


def test_disagreement_penalty_refuses_dynamics_without_member_returns():
    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.05, n_particles=8, n_elites=2, disagreement_penalty=1.0)
    task, dyn = _tiny_cartpole("random")
    start = StartStates(torch.zeros(1, task.obs_dim), np.zeros((1, 1)), np.zeros((1, 1)))
    planner = WarpCEMPlanner(cfg, *task.action_bounds, n_envs=1)
    with pytest.raises(ValueError, match="needs per-member returns"):
        planner.plan(dyn, start)
    with pytest.raises(ValueError, match="needs per-member returns"):
        planner.plan(_QuadraticDynamics(0.6), StartStates(torch.zeros(1, 1), np.zeros((1, 1)), np.zeros((1, 1))))


@pytest.mark.parametrize("member_mode", ["fixed", "random"])
def test_graph_replay_draws_fresh_noise_and_reads_new_start_states(member_mode):
    """Replays of the captured step equal eager steps: new start states, advancing device seeds (the
    sampler's, and in random mode the dynamics' member draw)."""
    task, dyn = _tiny_cartpole(member_mode)
    _, dyn_graphed = _tiny_cartpole(member_mode)
    cfg = PlannerConfig(horizon=0.2, plan_dt=0.01, cp_dt=0.05, n_particles=16, n_iterations=2, n_elites=4)
    b = 2
    obs = torch.randn(b, task.obs_dim, generator=torch.Generator().manual_seed(1))
    start = StartStates(obs, np.zeros((b, 1)), np.zeros((b, 1)))
    eager = WarpCEMPlanner(cfg, *task.action_bounds, n_envs=b, seed=3, graph=False)
    graphed = WarpCEMPlanner(cfg, *task.action_bounds, n_envs=b, seed=3, graph=True)
    for i in range(3):
        s = StartStates(obs + 0.1 * i, start.physics, start.warmstart)
        want, got = eager.plan(dyn, s), graphed.plan(dyn_graphed, s)
        for field in ("actions", "control_points", "expected_return", "expected_rewards", "n_diverged"):
            torch.testing.assert_close(getattr(got, field), getattr(want, field), rtol=0, atol=0)
        eager.shift(0.01)
        graphed.shift(0.01)
    assert eager.seed.item() == graphed.seed.item() == 3 + 3 * cfg.n_iterations
    assert graphed._rollouts[id(dyn_graphed)].graph is not None
    if member_mode == "random":
        assert dyn._seed.item() == dyn_graphed._seed.item() == 3 * cfg.n_iterations


@pytest.mark.parametrize("dt", [0.01, 0.02, 0.05, 0.13, 1.0])
def test_shift_matches_cem_planner(dt):
    cfg = PlannerConfig(horizon=0.5, plan_dt=0.01, cp_dt=0.05, n_particles=4, n_elites=2)
    low, high = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    ref = CEMPlanner(cfg, low, high, n_envs=2)
    planner = WarpCEMPlanner(cfg, low, high, n_envs=2)
    ref.mean = torch.randn(2, cfg.n_control_points, 2, generator=torch.Generator().manual_seed(0))
    planner.mean = ref.mean
    for _ in range(2):
        ref.shift(dt)
        planner.shift(dt)
        torch.testing.assert_close(planner.mean, ref.mean, rtol=0, atol=1e-6)
    planner.reset()
    torch.testing.assert_close(planner.mean, torch.zeros_like(planner.mean))


def test_all_diverged_environment_keeps_its_plan():
    class _Env1Diverges(_QuadraticDynamics):
        def rollout(self, start, actions, *, need_obs=False):
            out = super().rollout(start, actions)
            out.rewards[1] = float("nan")
            return out

    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.02, n_particles=16, n_iterations=2, n_elites=4)
    planner = WarpCEMPlanner(cfg, np.array([-1.0]), np.array([1.0]), n_envs=2, seed=1)
    planner.mean = torch.full((2, cfg.n_control_points, 1), 0.25)
    res = planner.plan(_Env1Diverges(0.6), StartStates(torch.zeros(2, 1), np.zeros((2, 1)), np.zeros((2, 1))))
    assert res.n_diverged.tolist() == [2 * cfg.n_iterations, cfg.n_particles * cfg.n_iterations]
    assert res.expected_return[1].item() == -float("inf") and torch.isfinite(res.expected_return[0])
    assert torch.isnan(res.expected_rewards[1]).all()
    torch.testing.assert_close(res.control_points[1], torch.full((cfg.n_control_points, 1), 0.25))
