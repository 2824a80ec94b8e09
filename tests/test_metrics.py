"""The multi-step MSE (warpmb.metrics): analytic values, a brute-force reference, divergence, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from warpmb import metrics
from warpmb.data import Episodes
from warpmb.ensemble import EnsembleMLP

from .test_train import BASE_DT, synthetic_episodes


def _constant_rate_model(rates: np.ndarray, dt: float = 0.02) -> EnsembleMLP:
    """Member e predicts the constant derivative rates[e] (last layer zero, its bias the rate)."""
    e, d = rates.shape
    m = EnsembleMLP(d, 1, ensemble_size=e, hidden_layers=2, hidden_units=8, dt=dt)
    with torch.no_grad():
        m.weights[-1].zero_()
        m.biases[-1].copy_(torch.tensor(rates, dtype=torch.float32))
    return m


def _still_episodes(n: int = 4, k: int = 100, d: int = 3) -> Episodes:
    """Observations constant within an episode (different per episode), random actions."""
    rng = np.random.default_rng(0)
    obs = np.repeat(rng.normal(size=(n, 1, d)), k + 1, axis=1).astype(np.float32)
    return Episodes(obs, rng.uniform(-1, 1, (n, k, 1)).astype(np.float32), np.zeros((n, k), np.float32),
                    np.zeros((n, k + 1, 1)), np.zeros((n, k + 1, 1)))


def test_constant_rate_models_give_the_analytic_mse_per_step_member_and_mean():
    """x^_k - x = k dt c_e, so step k scores mean_d (k dt c_ed)^2 / var_d; members +c and -c: the mean
    of per-member MSEs is positive (the ensemble-mean trajectory would score 0)."""
    c = np.array([[1.0, -2.0, 0.5], [-1.0, 2.0, -0.5]])
    var = np.array([0.5, 2.0, 1.0])
    r = metrics.multistep_mse_detail(_constant_rate_model(c), _still_episodes(), BASE_DT, 0.5, var)
    k = np.arange(1, 26)[:, None]
    per_step_member = ((k * 0.02 * c[:, None, :]) ** 2 / var).mean(-1)  # (E, T)
    assert r.horizon_steps == 25 and r.dt == 0.02 and r.n_starts == 4 * 26 and r.n_rollouts == 2 * 4 * 26
    np.testing.assert_allclose(r.per_step, per_step_member.mean(0), rtol=1e-5)
    np.testing.assert_allclose(r.per_member, per_step_member.mean(1), rtol=1e-5)
    np.testing.assert_allclose(r.mse, per_step_member.mean(), rtol=1e-5)
    per_dim = ((k * 0.02 * c[:, None, :]) ** 2 / var).mean((0, 1))  # (D,)
    np.testing.assert_allclose(r.per_dim, per_dim, rtol=1e-5)
    assert r.per_dim.mean() == pytest.approx(r.mse)
    assert r.n_nonfinite == 0 and not r.diverged
    # stride: every 5th start of the 26 per episode
    s = metrics.multistep_mse_detail(_constant_rate_model(c), _still_episodes(), BASE_DT, 0.5, var, stride=5)
    assert s.n_starts == 4 * 6
    np.testing.assert_allclose(s.mse, r.mse, rtol=1e-5)
    mse, curve = metrics.multistep_mse(_constant_rate_model(c), _still_episodes(), BASE_DT, 0.5, var,
                                       return_curve=True)
    assert mse == pytest.approx(r.mse) and curve.shape == (25,)


def test_matches_a_brute_force_rollout_with_the_recorded_actions():
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=16, dt=0.03)
    eps = synthetic_episodes(n=3, k=60)
    var = np.array([0.1, 2.0, 0.3, 5.0, 0.4])
    r = metrics.multistep_mse_detail(model, eps, BASE_DT, 0.25, var, stride=3, chunk=7)  # several chunks
    obs, act = eps.obs[:, ::3], eps.actions[:, ::3][:, :20]  # dt = 3 base steps, 20 model steps
    t_steps = 9  # ceil(0.25 / 0.03)
    errs = np.zeros((2, t_steps))
    errs_dim = np.zeros(5)
    n = 0
    for i in range(3):
        for t in range(0, 20 - t_steps + 1, 3):
            n += 1
            x = torch.tensor(obs[i, t]).expand(2, 1, 5)
            for s in range(t_steps):
                x = model.step(x, torch.tensor(act[i, t + s]).expand(2, 1, 1))
                e2 = ((x[:, 0].detach().double().numpy() - obs[i, t + s + 1]) ** 2) / var  # (E, D)
                errs[:, s] += e2.mean(-1)
                errs_dim += e2.mean(0) / t_steps
    assert r.n_starts == n and r.horizon_steps == t_steps
    np.testing.assert_allclose(r.per_member, errs.mean(1) / n, rtol=1e-4)
    np.testing.assert_allclose(r.per_step, errs.mean(0) / n, rtol=1e-4)
    np.testing.assert_allclose(r.per_dim, errs_dim / n, rtol=1e-3)  # fp32 batched vs one-by-one matmuls, per dimension
    # obs_var=None normalises by the variance of the episodes' observations (at the model step)
    v = obs[:, :21].reshape(-1, 5).astype(np.float64).var(0)
    np.testing.assert_allclose(metrics.multistep_mse(model, eps, BASE_DT, 0.25, None, stride=3),
                               metrics.multistep_mse(model, eps, BASE_DT, 0.25, v, stride=3), rtol=1e-6)


@pytest.mark.parametrize("bad", [float("inf"), float("nan")])
def test_a_diverging_member_is_reported_not_hidden(bad):
    c = np.array([[0.1, 0.2, 0.3], [bad, 0.0, 0.0]])
    r = metrics.multistep_mse_detail(_constant_rate_model(c), _still_episodes(), BASE_DT, 0.5, np.ones(3))
    assert not math.isfinite(r.mse)  # inf turns into nan once fed back through the network
    assert r.diverged and r.n_nonfinite == r.n_starts  # every rollout of member 1
    assert math.isfinite(r.per_member[0]) and not math.isfinite(r.per_member[1])
    assert not math.isfinite(metrics.multistep_mse(_constant_rate_model(c), _still_episodes(), BASE_DT))


def test_gaussian_models_are_scored_on_their_mean():
    torch.manual_seed(0)
    g = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=16, head="gaussian", dt=0.02)
    d = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=16, dt=0.02)
    with torch.no_grad():  # the deterministic twin: the Gaussian head's mean half of the last layer
        for (wd, bd), (wg, bg) in zip(zip(d.weights, d.biases), zip(g.weights, g.biases)):
            wd.copy_(wg[..., : wd.shape[-1]])
            bd.copy_(bg[..., : bd.shape[-1]])
    eps = synthetic_episodes(n=2, k=60)
    # equal up to float rounding: the two last layers differ in width, so BLAS may sum them in another
    # order (seen at 4e-12 relative in CI); scoring a sample of the Gaussian would differ by far more
    mse_d = metrics.multistep_mse(d, eps, BASE_DT, 0.2)
    assert metrics.multistep_mse(g, eps, BASE_DT, 0.2) == pytest.approx(mse_d, rel=1e-6)


def test_horizon_steps_and_bad_input():
    assert metrics.horizon_steps(0.5, 0.01) == 50 and metrics.horizon_steps(0.5, 0.025) == 20
    assert metrics.horizon_steps(0.5, 0.04) == 13  # 0.52 s: the horizon is rounded up to whole steps
    model = _constant_rate_model(np.zeros((1, 3)), dt=0.015)
    with pytest.raises(ValueError, match="0.015 s is not a multiple of the data's base step 0.01 s"):
        metrics.multistep_mse(model, _still_episodes(), BASE_DT)
    model = _constant_rate_model(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="a 2.5 s horizon is 125 steps of 0.02 s; the episodes have only 50"):
        metrics.multistep_mse(model, _still_episodes(), BASE_DT, 2.5)
    with pytest.raises(ValueError, match=r"obs_var must have shape \(3,\)"):
        metrics.multistep_mse(model, _still_episodes(), BASE_DT, 0.5, np.ones(4))
    with pytest.raises(ValueError, match="stride=0"):
        metrics.multistep_mse(model, _still_episodes(), BASE_DT, stride=0)


def test_pooled_mse_is_every_start_of_every_part_under_one_variance():
    """pooled_multistep_mse: each part scored with the variance of all parts' observations (computed here
    with numpy), the pool equal to the MSE of the concatenated episodes where the parts are of one
    length and to the start-weighted mean where they are not; a part shorter than the horizon is left
    out and named; none left: ValueError."""
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=16, dt=0.02)
    a, b = synthetic_episodes(n=3, k=100, seed=1), synthetic_episodes(n=2, k=100, seed=2)
    short, tiny = synthetic_episodes(n=4, k=60, seed=3), synthetic_episodes(n=2, k=20, seed=4)
    var = np.concatenate([np.asarray(p.obs, np.float64).reshape(-1, 5) for p in (a, b, short, tiny)]).var(0)
    np.testing.assert_allclose(metrics.pooled_variance([a, b, short, tiny]), var, rtol=1e-12)
    r = metrics.pooled_multistep_mse(model, {"a": a, "b": b, "short": short, "tiny": tiny}, BASE_DT, 0.5)
    assert set(r.by_part) == {"a", "b", "short"} and "only 10" in r.left_out["tiny"]
    assert r.n_starts == {"a": 3 * 26, "b": 2 * 26, "short": 4 * 6}  # 50 and 30 model steps, 25 predicted
    for name, eps in (("a", a), ("b", b), ("short", short)):
        assert r.by_part[name] == pytest.approx(metrics.multistep_mse(model, eps, BASE_DT, 0.5, var), rel=1e-6)
    same_length = metrics.pooled_multistep_mse(model, {"a": a, "b": b}, BASE_DT, 0.5, var)
    concat = metrics.multistep_mse(model, Episodes.concat([a, b]), BASE_DT, 0.5, var)
    assert same_length.mse == pytest.approx(concat, rel=1e-6)
    weighted = (r.by_part["a"] * 78 + r.by_part["b"] * 52 + r.by_part["short"] * 24) / 154
    assert r.mse == pytest.approx(weighted, rel=1e-9)
    with pytest.raises(ValueError, match="no part has a start.*tiny"):
        metrics.pooled_multistep_mse(model, {"tiny": tiny}, BASE_DT, 0.5)
