"""The torch learned-model backend: members held fixed per sequence, averaged; random member mode."""

import numpy as np
import pytest
import torch

from warpmb.backends.learned import TorchEnsembleDynamics
from warpmb.backends.protocol import StartStates
from warpmb.config import paper_model
from warpmb.ensemble import EnsembleMLP
from warpmb.planner import CEMPlanner
from warpmb.config import paper_planner
from warpmb.tasks import get_task


def _model(task, e, head="deterministic", units=16, seed=0):
    torch.manual_seed(seed)
    return EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=e, hidden_layers=2, hidden_units=units,
                       activation="swish", head=head, dt=0.01)


def _start(task, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    return StartStates(obs=torch.randn(b, task.obs_dim, generator=g), physics=np.zeros((b, 1)),
                       warmstart=np.zeros((b, 1)))


def _single(model, i):
    """Member i of ``model`` as a one-member ensemble."""
    m = EnsembleMLP(model.obs_dim, model.act_dim, ensemble_size=1, hidden_layers=model.hidden_layers,
                    hidden_units=model.hidden_units, activation=model.activation, head=model.head, dt=model.dt)
    with torch.no_grad():
        for dst, src in zip(m.weights, model.weights):
            dst.copy_(src[i:i + 1])
        for dst, src in zip(m.biases, model.biases):
            dst.copy_(src[i:i + 1])
    return m


def test_fixed_members_average_the_single_member_rollouts():
    task = get_task("walker-walk")
    model = _model(task, 3)
    start = _start(task, 2)
    acts = torch.rand(2, 4, 6, task.act_dim) * 2 - 1
    out = TorchEnsembleDynamics(model, task).rollout(start, acts, need_obs=True)
    singles = [TorchEnsembleDynamics(_single(model, i), task).rollout(start, acts, need_obs=True) for i in range(3)]
    torch.testing.assert_close(out.rewards, torch.stack([s.rewards for s in singles]).mean(0), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.obs, torch.stack([s.obs for s in singles]).mean(0), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.member_returns, torch.stack([s.rewards.sum(-1) for s in singles]),
                               atol=1e-5, rtol=0)
    # a step by hand for member 1: x1 = x0 + dt * f(x0, a0)
    x0 = start.obs[1]
    a0 = acts[1, 2, 0]
    f, _ = _single(model, 1)(x0[None, None], a0[None, None])
    x1 = x0 + 0.01 * f[0, 0]
    torch.testing.assert_close(singles[1].obs[1, 2, 0], x1, atol=1e-6, rtol=0)
    torch.testing.assert_close(singles[1].rewards[1, 2, 0], task.reward(x1, a0), atol=1e-6, rtol=0)


def test_random_member_mode_returns_one_members_rewards():
    task = get_task("cartpole-swingup")
    model = _model(task, 4)
    start = _start(task, 3)
    acts = torch.rand(3, 5, 4, 1) * 2 - 1
    out = TorchEnsembleDynamics(model, task, member_mode="random", seed=1).rollout(start, acts)
    per_member = out.member_returns  # (E, B, P)
    ret = out.rewards.sum(-1)
    match = (per_member - ret[None]).abs().min(0).values
    assert float(match.max()) < 1e-5


def test_gaussian_head_is_seeded_and_stochastic():
    task = get_task("cartpole-swingup")
    model = _model(task, 2, head="gaussian")
    start = _start(task, 1)
    acts = torch.zeros(1, 3, 5, 1)
    a = TorchEnsembleDynamics(model, task, seed=3).rollout(start, acts, need_obs=True).obs
    b = TorchEnsembleDynamics(model, task, seed=3).rollout(start, acts, need_obs=True).obs
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert float((a[0, 0] - a[0, 1]).abs().max()) > 0  # same actions, different noise per sequence


def test_mean_model_is_the_gaussian_heads_mean_with_xi_zero():
    """EnsembleMLP.mean_model(): its f is the Gaussian head's mu (float64, to 1e-12), a planner rollout
    with it equals the Gaussian model stepped by hand with xi = 0, and it is a copy."""
    task = get_task("cartpole-swingup")
    gauss = _model(task, 3, head="gaussian").double()
    with torch.no_grad():
        gauss.set_normalization(torch.rand(gauss.in_dim) - 0.5, torch.rand(gauss.in_dim) + 0.5,
                                torch.rand(task.obs_dim) - 0.5, torch.rand(task.obs_dim) + 0.5)
    state = torch.random.get_rng_state()
    det = gauss.mean_model()
    assert torch.equal(torch.random.get_rng_state(), state)  # no hidden draw from torch's global RNG
    assert det.head == "deterministic" and det.ensemble_size == 3 and det.in_mean.dtype == torch.float64
    x = torch.randn(3, 7, task.obs_dim, dtype=torch.float64)
    a = torch.rand(3, 7, task.act_dim, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        mu, std = gauss(x, a)
        f, none = det(x, a)
    assert none is None and float(std.min()) > 0
    torch.testing.assert_close(f, mu, rtol=1e-12, atol=1e-12)

    gauss32, det32 = gauss.float(), gauss.float().mean_model()
    start = _start(task, 2)
    acts = torch.rand(2, 4, 5, task.act_dim) * 2 - 1
    out = TorchEnsembleDynamics(det32, task).rollout(start, acts, need_obs=True)
    x = start.obs[None, :, None].expand(3, 2, 4, task.obs_dim).reshape(3, 8, task.obs_dim)
    rewards = []
    for k in range(5):
        ak = acts[:, :, k].reshape(1, 8, -1).expand(3, -1, -1)
        x = gauss32.step(x, ak, xi=torch.zeros_like(x))
        rewards.append(task.reward(x, ak))
    torch.testing.assert_close(out.rewards, torch.stack(rewards, -1).mean(0).reshape(2, 4, 5), rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        gauss32.weights[0].zero_()
    assert float(det32.weights[0].abs().max()) > 0  # a copy, not a view
    with pytest.raises(ValueError, match="needs a Gaussian head"):
        det32.mean_model()


def test_planner_runs_on_a_learned_model_and_reports_divergence():
    task = get_task("cartpole-swingup")
    model = _model(task, 2)
    with torch.no_grad():
        model.weights[-1][0].fill_(float("nan"))  # member 0 diverges: every averaged return is NaN
    cfg = paper_planner("cartpole").replace(n_particles=16, n_elites=4, horizon=0.1)
    planner = CEMPlanner(cfg, *task.action_bounds, n_envs=2)
    res = planner.plan(TorchEnsembleDynamics(model, task), _start(task, 2))
    assert res.n_diverged.tolist() == [16, 16]


def test_mismatched_model_and_bad_member_mode_are_refused():
    task = get_task("walker-walk")
    with pytest.raises(ValueError, match="task cartpole-swingup has obs 5"):
        TorchEnsembleDynamics(_model(task, 1), get_task("cartpole-swingup"))
    with pytest.raises(ValueError, match="member_mode='each'"):
        TorchEnsembleDynamics(_model(task, 1), task, member_mode="each")


def test_paper_model_table():
    m = paper_model("walker", "det")
    assert (m.hidden_layers, m.hidden_units, m.activation, m.dt, m.multistep_horizon) == (3, 256, "swish", 0.01, 5)
    # walker MLP 31-256-256-256-25
    assert m.flops_per_row_step(25, 6) == 2 * (31 * 256 + 256 * 256 * 2 + 256 * 25)
    with pytest.raises(ValueError, match="allowed: det, stoch"):
        paper_model("walker", "bayes")


def test_compiled_steps_equal_eager():
    """compile=True (torch.compile of each horizon step, the bench's learned/torch-compile) changes
    nothing but speed: same rewards and member returns as the eager loop."""
    task = get_task("cartpole-swingup")
    torch.manual_seed(0)
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=2, hidden_layers=2, hidden_units=16,
                        activation="swish", head="deterministic", dt=0.01)
    actions = torch.rand(2, 3, 7, task.act_dim) * 2 - 1
    start = StartStates(torch.randn(2, task.obs_dim), None, None)
    eager = TorchEnsembleDynamics(model, task).rollout(start, actions)
    compiled = TorchEnsembleDynamics(model, task, compile=True).rollout(start, actions)
    torch.testing.assert_close(compiled.rewards, eager.rewards, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(compiled.member_returns, eager.member_returns, rtol=1e-5, atol=1e-5)
    assert float(eager.rewards.std()) > 1e-3  # the comparison discriminates
    gauss = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=2, hidden_layers=2, hidden_units=16,
                        activation="swish", head="gaussian", dt=0.01)
    with pytest.raises(ValueError, match="deterministic head only"):
        TorchEnsembleDynamics(gauss, task, compile=True)


def _rounded_step(model, x, a, dtype):
    """One Euler step by hand in float64, every matmul input (normalized input, weights, activations)
    rounded to ``dtype`` first: what fp32 accumulation of 16-bit products computes, to fp32's rounding."""
    r = lambda t: t.to(dtype).double()  # noqa: E731
    h = (torch.cat((x, a), -1).double() - model.in_mean.double()) / model.in_std.double()
    for i, (w, b) in enumerate(zip(model.weights, model.biases)):
        h = b.double().unsqueeze(1) + torch.bmm(r(h), r(w.detach()))
        if i < len(model.weights) - 1:
            h = torch.nn.functional.silu(h)
    return (x.double() + model.dt * (h * model.out_std.double() + model.out_mean.double())).float()


@pytest.mark.parametrize("precision,dtype", [("fp16", torch.float16), ("bf16", torch.bfloat16)])
def test_mixed_precision_rounds_matmul_inputs_and_accumulates_in_fp32(precision, dtype):
    """precision fp16/bf16: every layer's input and weights rounded to 16 bits, products summed in fp32
    (against a float64 loop over the rounded values, 1e-5 x scale); far from the fp32 rollout; the
    16-bit weights follow in-place updates of the parameters; torch.compile computes the same."""
    task = get_task("cartpole-swingup")
    model = _model(task, 2, units=64)
    start = _start(task, 2)
    acts = torch.rand(2, 3, 5, task.act_dim, generator=torch.Generator().manual_seed(1)) * 2 - 1
    dyn = TorchEnsembleDynamics(model, task, precision=precision)
    out = dyn.rollout(start, acts, need_obs=True)
    x = start.obs.repeat_interleave(3, 0)[None].expand(2, -1, -1)
    u = acts.reshape(1, 6, 5, -1).expand(2, -1, -1, -1)
    ref = []
    for k in range(5):
        x = _rounded_step(model, x, u[:, :, k], dtype)
        ref.append(x)
    ref_obs = torch.stack(ref, 2).mean(0).reshape(2, 3, 5, -1)
    scale = max(1.0, float(ref_obs.abs().max()))
    torch.testing.assert_close(out.obs, ref_obs, rtol=0, atol=1e-5 * scale)
    fp32 = TorchEnsembleDynamics(model, task).rollout(start, acts, need_obs=True)
    assert float((out.obs - fp32.obs).abs().max()) > 10 * float((out.obs - ref_obs).abs().max())
    compiled = TorchEnsembleDynamics(model, task, precision=precision, compile=True).rollout(start, acts)
    torch.testing.assert_close(compiled.rewards, out.rewards, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        model.weights[0].mul_(-1.0)
    again = dyn.rollout(start, acts, need_obs=True)
    assert float((again.obs - out.obs).abs().max()) > 1e-3
    flipped = TorchEnsembleDynamics(model, task, precision=precision).rollout(start, acts, need_obs=True)
    torch.testing.assert_close(again.obs, flipped.obs, rtol=0, atol=0)
    with pytest.raises(ValueError, match="precision='fp8' is not known; allowed: fp32, tf32, fp16, bf16"):
        TorchEnsembleDynamics(model, task, precision="fp8")
