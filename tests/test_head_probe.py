"""python -m warpmb.diagnose head_probe against a hand-computed answer: an ensemble whose last layer is
zero predicts the output mean and the std bound_std(0) everywhere, so its per-dimension error and std
follow from the dataset's test split in numpy."""

from __future__ import annotations

import math

import numpy as np
import torch

from warpmb.data import subsample
from warpmb.diagnose import head_probe
from warpmb.ensemble import EnsembleMLP, bound_std, std_supremum

from .test_train import BASE_DT, synthetic_dataset


def test_head_probe_of_a_constant_gaussian_ensemble(tmp_path):
    ds = synthetic_dataset(tmp_path / "data")
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_units=16, head="gaussian", dt=2 * BASE_DT, s_max=0.5)
    out_mean, out_std = torch.linspace(-1.0, 1.0, 5), torch.linspace(0.5, 2.0, 5)
    model.set_normalization(torch.zeros(6), torch.ones(6), out_mean, out_std)
    with torch.no_grad():
        model.weights[-1].zero_()
        model.biases[-1].zero_()
        model.biases[-1][1, 5 + 2] = 10.0  # member 1's std of dimension 2 at its supremum
    got = head_probe.probe(model, ds)

    ep = subsample(ds.split("test"), ds.base_dt, model.dt)
    target = ((ep.obs[:, 1:] - ep.obs[:, :-1]) / model.dt).reshape(-1, 5).astype(np.float64)
    want_err = np.abs(out_mean.numpy() - target).mean(0) / out_std.numpy()
    np.testing.assert_allclose(got["abs_err"], want_err, rtol=1e-4)
    s0 = float(bound_std(torch.zeros(()), model.s_min, model.s_max))
    s_hi = float(bound_std(torch.tensor(10.0), model.s_min, model.s_max))
    want_std = np.full(5, s0)
    want_std[2] = (s0 + s_hi) / 2
    np.testing.assert_allclose(got["std"], want_std, rtol=1e-5)
    want_at = np.zeros(5)
    want_at[2] = 0.5  # one member of two, on every transition
    np.testing.assert_array_equal(got["at_bound"], want_at)
    sup = model.s_min + math.log1p(math.exp(model.s_max - model.s_min))
    assert s0 < 0.9 * sup < s_hi < sup
    assert math.isclose(std_supremum(model.s_min, model.s_max), sup, rel_tol=1e-12)


def test_log_std_bound_reaches_a_tight_s_max():
    """The log-std head holds an upper bound the std head cannot (its supremum is s_min + s_max, where
    the std head's s_min + softplus(s_max - s_min) is never below s_min + log 2): checked at s_max = 0.1
    against the closed forms, with the raw outputs far past both bounds and in between."""
    s_min, s_max = 1e-3, 0.1
    raw = torch.linspace(-60.0, 60.0, 2001, dtype=torch.float64)
    log_head = bound_std(raw, s_min, s_max, "log-std")
    std_head = bound_std(raw, s_min, s_max)
    assert math.isclose(std_supremum(s_min, s_max, "log-std"), s_min + s_max, rel_tol=1e-15)
    assert math.isclose(float(log_head[-1]), s_min + s_max, rel_tol=1e-9)
    assert math.isclose(float(log_head[0]), s_min, rel_tol=1e-9)
    assert bool((log_head >= s_min).all())
    assert bool((log_head <= (s_min + s_max) * (1 + 1e-12)).all())  # (exp rounds a hair above it far out)
    assert bool((log_head[1:] >= log_head[:-1]).all())  # monotone in the raw output
    # In between it is exp of the soft clamp of raw into (log s_min, log s_max), by hand:
    sp = lambda z: math.log1p(math.exp(-abs(z))) + max(z, 0.0)  # noqa: E731
    lo, hi = math.log(s_min), math.log(s_max)
    for r in (-5.0, -2.3, 0.0, 1.0):
        want = math.exp(lo + sp(hi - sp(hi - r) - lo))
        assert math.isclose(float(bound_std(torch.tensor(r, dtype=torch.float64), s_min, s_max, "log-std")), want,
                            rel_tol=1e-12)
    # The std head at the same bounds tops out at 0.745, not 0.1.
    assert math.isclose(float(std_head[-1]), std_supremum(s_min, s_max), rel_tol=1e-9)
    assert std_supremum(s_min, s_max) > 0.74


def test_head_probe_counts_the_log_std_heads_bound(tmp_path):
    """at_bound is measured against the log-std head's own supremum (s_min + s_max)."""
    ds = synthetic_dataset(tmp_path / "data")
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_units=16, head="gaussian", dt=2 * BASE_DT, s_max=0.1,
                        std_param="log-std")
    model.set_normalization(torch.zeros(6), torch.ones(6), torch.zeros(5), torch.ones(5))
    with torch.no_grad():
        model.weights[-1].zero_()
        model.biases[-1].zero_()
        model.biases[-1][:, 5:] = -5.0  # std 0.004 (raw 0 would give 0.091, within 10% of the bound)
        model.biases[-1][0, 5 + 4] = 10.0  # member 0's std of dimension 4 at 0.101
    got = head_probe.probe(model, ds)
    want_at = np.zeros(5)
    want_at[4] = 0.5
    np.testing.assert_array_equal(got["at_bound"], want_at)
    assert got["std"][4] > 0.5 * (model.s_min + model.s_max)
