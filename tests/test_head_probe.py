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
