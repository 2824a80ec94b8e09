"""kernels/ensemble_mlp.py against the torch reference warpmb.ensemble.EnsembleMLP on Warp's CPU device.

Tolerance (fp32): |kernel - torch| <= 1e-5 * scale, scale = max(1, max |torch|). The two sides sum
dot products of length <= 256 in different orders (the kernel sequentially, torch in blocks);
each rounding is ~6e-8 relative, so the worst case over 256 terms of size <= 1 is ~1.5e-5 and
the typical error is ~1e-6 (measured here: <= 3.5e-7 * scale). Bugs move outputs far more (changing
elu's constant 1 to 0.999 was caught); test_tolerance_catches_a_wrong_kernel checks that the
tolerance is tight enough to see a wrong activation.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
import warp as wp

from warpmb.kernels import ensemble_mlp  # conftest.py sets the kernel cache and initialises Warp
from warpmb.ensemble import ACTIVATIONS, EnsembleMLP

DEVICE = "cpu"
REL_TOL = 1e-5  # see the module docstring
E = 5  # ensemble members, as in the paper
N = 7  # rows per member: small, and not a multiple of anything

# (hidden_layers, hidden_units, obs_dim, act_dim): cartpole-like 2x128 (in 6, out 5) and
# walker-like 3x256 (in 31, out 25).
SIZES = [(2, 128, 5, 1), (3, 256, 25, 6)]


def _tol(ref: torch.Tensor) -> float:
    return REL_TOL * max(1.0, float(ref.abs().max()))


def _make_model(hidden_layers, hidden_units, obs_dim, act_dim, activation, head, seed=0, dt=0.05,
                std_param="std", s_max=0.8) -> EnsembleMLP:
    torch.manual_seed(seed)
    model = EnsembleMLP(
        obs_dim,
        act_dim,
        ensemble_size=E,
        hidden_layers=hidden_layers,
        hidden_units=hidden_units,
        activation=activation,
        head=head,
        dt=dt,
        s_min=0.01,
        s_max=s_max,
        std_param=std_param,
    )
    in_dim = obs_dim + act_dim
    # Non-trivial statistics so that a missing (de-)normalization shows.
    model.set_normalization(
        in_mean=0.5 * torch.randn(in_dim),
        in_std=0.5 + torch.rand(in_dim),
        out_mean=torch.randn(obs_dim),
        out_std=0.5 + 2.0 * torch.rand(obs_dim),
    )
    return model


def _inputs(model: EnsembleMLP, n: int = N, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = model.in_mean[: model.obs_dim] + model.in_std[: model.obs_dim] * torch.randn(E, n, model.obs_dim, generator=g)
    act = torch.rand(E, n, model.act_dim, generator=g) * 2.0 - 1.0
    return obs, act


def _kernel_forward(params, obs, act):
    mean = torch.empty_like(obs)
    std = torch.empty_like(obs) if params.gaussian else None
    ensemble_mlp.ensemble_forward(
        params,
        wp.from_torch(obs),
        wp.from_torch(act),
        wp.from_torch(mean),
        wp.from_torch(std) if std is not None else None,
    )
    return mean, std


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("head", ["deterministic", "gaussian"])
@pytest.mark.parametrize("activation", ACTIVATIONS)
def test_forward_and_step_match_torch(size, head, activation):
    model = _make_model(*size, activation, head)
    params = ensemble_mlp.params_from_torch(model)
    obs, act = _inputs(model)
    with torch.no_grad():
        ref_mean, ref_std = model(obs, act)
        xi = torch.randn(obs.shape, generator=torch.Generator().manual_seed(2)) if head == "gaussian" else None
        ref_next = model.step(obs, act, xi)

    mean, std = _kernel_forward(params, obs, act)
    torch.testing.assert_close(mean, ref_mean, rtol=0.0, atol=_tol(ref_mean))
    if head == "gaussian":
        torch.testing.assert_close(std, ref_std, rtol=0.0, atol=_tol(ref_std))
        assert bool(torch.all(std > model.s_min * model.out_std))

    # Step with caller-owned scratch buffers, as a planner would.
    scratch = ensemble_mlp.allocate_scratch(params, N)
    nxt = torch.empty_like(obs)
    ensemble_mlp.ensemble_step(
        params,
        wp.from_torch(obs),
        wp.from_torch(act),
        wp.from_torch(nxt),
        xi=wp.from_torch(xi) if xi is not None else None,
        scratch=scratch,
    )
    torch.testing.assert_close(nxt, ref_next, rtol=0.0, atol=_tol(ref_next))
    # The step must move the state: dt * f is far above the tolerance.
    assert float((ref_next - obs).abs().max()) > 100 * _tol(ref_next)


@pytest.mark.parametrize("std_param,s_max", [("std", 0.8), ("log-std", 0.8), ("log-std", 0.05)])
def test_std_bound_saturates_like_torch(std_param, s_max):
    """Raw std outputs far beyond both bounds exercise both softplus branches, for either head (the
    log-std one at a bound the std head cannot hold, 0.05)."""
    model = _make_model(2, 128, 5, 1, "elu", "gaussian", std_param=std_param, s_max=s_max)
    with torch.no_grad():
        model.weights[-1].mul_(200.0)  # raw outputs of size ~100, both signs
    params = ensemble_mlp.params_from_torch(model)
    assert params.head_code == (2 if std_param == "log-std" else 1)
    obs, act = _inputs(model, n=32)
    with torch.no_grad():
        _, ref_std = model(obs, act)
    _, std = _kernel_forward(params, obs, act)
    torch.testing.assert_close(std, ref_std, rtol=0.0, atol=_tol(ref_std))
    sigma = std / model.out_std  # normalized units
    assert float(sigma.min()) < 1.5 * model.s_min  # saturated at the lower bound somewhere
    assert float(sigma.max()) > 0.9 * model.s_max  # and near the upper bound somewhere
    # Far below, sigma = s_min + exp(-100) rounds to s_min in fp32; allow the division's rounding.
    assert float(sigma.min()) >= model.s_min * (1.0 - 1e-6)
    if std_param == "log-std":  # its supremum is s_min + s_max
        assert float(sigma.max()) <= (model.s_min + model.s_max) * (1.0 + 1e-6)


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_log_std_forward_and_step_match_torch(size):
    model = _make_model(*size, "swish", "gaussian", std_param="log-std", s_max=0.3)
    params = ensemble_mlp.params_from_torch(model)
    obs, act = _inputs(model)
    xi = torch.randn(obs.shape, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref_mean, ref_std = model(obs, act)
        ref_next = model.step(obs, act, xi)
        other = _make_model(*size, "swish", "gaussian", std_param="std", s_max=0.3)(obs, act)[1]
    assert float((ref_std - other).abs().max()) > 100 * _tol(ref_std)  # the two heads differ here
    mean, std = _kernel_forward(params, obs, act)
    torch.testing.assert_close(mean, ref_mean, rtol=0.0, atol=_tol(ref_mean))
    torch.testing.assert_close(std, ref_std, rtol=0.0, atol=_tol(ref_std))
    nxt = torch.empty_like(obs)
    ensemble_mlp.ensemble_step(params, wp.from_torch(obs), wp.from_torch(act), wp.from_torch(nxt),
                               xi=wp.from_torch(xi))
    torch.testing.assert_close(nxt, ref_next, rtol=0.0, atol=_tol(ref_next))


def test_views_alias_torch_parameters():
    """In-place updates of the torch tensors are seen by the kernel without a new params object."""
    model = _make_model(2, 128, 5, 1, "swish", "deterministic")
    params = ensemble_mlp.params_from_torch(model)
    obs, act = _inputs(model)
    before, _ = _kernel_forward(params, obs, act)
    with torch.no_grad():
        model.weights[1].mul_(1.5)
        model.biases[0].add_(0.25)
        model.set_normalization(model.in_mean + 0.1, model.in_std * 2.0, model.out_mean - 1.0, model.out_std * 3.0)
        ref, _ = model(obs, act)
    after, _ = _kernel_forward(params, obs, act)
    assert float((after - before).abs().max()) > 0.1
    torch.testing.assert_close(after, ref, rtol=0.0, atol=_tol(ref))


def test_tolerance_catches_a_wrong_kernel():
    """Negative control: a kernel run with the wrong activation must fail the comparison."""
    model = _make_model(3, 256, 25, 6, "swish", "deterministic")
    wrong = dataclasses.replace(ensemble_mlp.params_from_torch(model), activation=ensemble_mlp.ACTIVATION_CODES["elu"])
    obs, act = _inputs(model)
    with torch.no_grad():
        ref, _ = model(obs, act)
    mean, _ = _kernel_forward(wrong, obs, act)
    assert float((mean - ref).abs().max()) > 1000 * _tol(ref)


def test_drawn_noise_is_standard_normal_and_seeded():
    model = _make_model(2, 128, 5, 1, "relu", "gaussian", dt=0.01)
    params = ensemble_mlp.params_from_torch(model)
    obs, act = _inputs(model, n=400)
    with torch.no_grad():
        mu, sigma = model(obs, act)

    def run(seed):
        nxt = torch.empty_like(obs)
        ensemble_mlp.ensemble_step(params, wp.from_torch(obs), wp.from_torch(act), wp.from_torch(nxt), seed=seed)
        return nxt

    a, b = run(3), run(wp.array([3], dtype=wp.int32, device=DEVICE))
    c = run(4)
    assert torch.equal(a, b)  # same seed, int or device array: same draw
    assert not torch.equal(a, c)
    xi = ((a - obs) / model.dt - mu) / sigma  # recover the noise: 5 x 400 x 5 = 10000 samples
    # Mean and std of 10000 N(0, 1) samples: standard errors 0.01 and 0.007; allow ~5 sigma.
    assert abs(float(xi.mean())) < 0.05
    assert abs(float(xi.std()) - 1.0) < 0.05


def test_activation_codes_cover_the_reference():
    assert sorted(ensemble_mlp.ACTIVATION_CODES) == sorted(ACTIVATIONS)


def test_constructor_rejects_bad_arguments():
    good = dict(obs_dim=5, act_dim=1)
    cases = [
        (dict(hidden_layers=1), "hidden_layers"),
        (dict(hidden_layers=5), "hidden_layers"),
        (dict(hidden_units=4), "hidden_units"),
        (dict(hidden_units=4096), "hidden_units"),
        (dict(activation="tanh"), "activation"),
        (dict(head="mixture"), "head"),
        (dict(dt=0.0), "dt"),
        (dict(ensemble_size=0), "ensemble_size"),
        (dict(s_min=0.0), "s_min"),
        (dict(s_min=0.5, s_max=0.5), "s_max"),
    ]
    for kwargs, field in cases:
        with pytest.raises(ValueError, match=field):
            EnsembleMLP(**good, **kwargs)
    with pytest.raises(ValueError, match="obs_dim"):
        EnsembleMLP(0, 1)


def test_host_functions_reject_bad_shapes():
    model = _make_model(2, 128, 5, 1, "relu", "deterministic")
    params = ensemble_mlp.params_from_torch(model)
    obs, act = _inputs(model)
    out = wp.from_torch(torch.empty_like(obs))
    with pytest.raises(ValueError, match="act"):
        ensemble_mlp.ensemble_forward(params, wp.from_torch(obs), wp.from_torch(act[:, :3]), out)
    with pytest.raises(ValueError, match="obs"):  # 4 members for an ensemble of 5
        ensemble_mlp.ensemble_forward(params, wp.from_torch(obs[:4]), wp.from_torch(act[:4]), out)
    with pytest.raises(ValueError, match="xi"):
        ensemble_mlp.ensemble_step(params, wp.from_torch(obs), wp.from_torch(act), out, xi=out)
    with pytest.raises(ValueError, match="xi"):
        model.step(obs, act, xi=torch.zeros_like(obs))
