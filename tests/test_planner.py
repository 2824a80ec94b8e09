"""CEM planner pieces: colored noise, interpolation, config validation, selection, and planning quality."""

import dataclasses

import numpy as np
import pytest
import torch

from warpmb.agent import MPCAgent
from warpmb.episodes import step_physics
from warpmb.backends.protocol import Rollout, StartStates
from warpmb.backends.learned import TorchEnsembleDynamics
from warpmb.colored_noise import colored_noise
from warpmb.ensemble import EnsembleMLP
from warpmb.config import PlannerConfig, paper_planner
from warpmb.planner import CEMPlanner, interpolation_matrix
from warpmb.tasks import get_task

from .helpers import start_of


def lag1_autocorr(x: torch.Tensor) -> float:
    """E[x_t x_t+1] / E[x_t^2] over samples (the noise has zero mean; demeaning each short sequence
    would bias white noise by -1/n)."""
    return float((x[..., 1:] * x[..., :-1]).mean() / (x * x).mean())


@pytest.mark.parametrize("n", [10, 19, 64])
def test_colored_noise_has_zero_mean_unit_variance_and_smoothness_rising_with_beta(n):
    g = torch.Generator().manual_seed(0)
    corr = []
    for beta in (0.0, 1.0, 2.0, 3.0):
        x = colored_noise((20000, n), beta, generator=g)
        assert x.shape == (20000, n)
        # 20000 x n samples: the standard error of the mean is well below 0.05
        assert abs(float(x.mean())) < 0.05
        assert abs(float(x.var()) - 1.0) < 0.08
        corr.append(lag1_autocorr(x))
    assert abs(corr[0]) < 0.05  # beta = 0 is white
    assert all(b > a for a, b in zip(corr, corr[1:])), corr
    assert corr[2] > 0.5  # beta = 2 is clearly smooth


def test_colored_noise_rejects_negative_beta():
    with pytest.raises(ValueError, match="beta"):
        colored_noise((3, 8), -0.5)


@pytest.mark.parametrize("domain", ["cartpole", "finger", "ball_in_cup", "walker", "humanoid"])
def test_interpolation_matches_numpy_interp(domain):
    cfg = paper_planner(domain)
    times = np.arange(cfg.n_steps) * cfg.plan_dt
    w = interpolation_matrix(times, cfg.cp_dt, cfg.n_control_points).double().numpy()
    cps = np.random.default_rng(0).normal(size=cfg.n_control_points)
    grid = np.arange(cfg.n_control_points) * cfg.cp_dt
    np.testing.assert_allclose(w @ cps, np.interp(times, grid, cps), rtol=0, atol=1e-6)  # float32 weights
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)


def test_paper_grid_sizes():
    sizes = {d: (paper_planner(d).n_steps, paper_planner(d).n_control_points)
             for d in ("cartpole", "finger", "ball_in_cup", "walker", "humanoid")}
    assert sizes == {"cartpole": (125, 63), "finger": (25, 19), "ball_in_cup": (19, 19), "walker": (50, 10),
                     "humanoid": (25, 25)}


@pytest.mark.parametrize("field,value,match", [
    ("n_particles", 0, "n_particles=0 must be an integer >= 1"),
    ("horizon", 0.0, "horizon=0.0 must be a finite number > 0"),
    ("beta", -1.0, "beta=-1.0 must be >= 0"),
    ("sigma", -0.1, "sigma=-0.1 must be >= 0"),
    ("n_iterations", 0, "n_iterations=0"),
    ("execute", "best", "execute='best' must be one of"),
    ("momentum", 1.0, r"momentum=1.0 must be in \[0, 1\)"),
    ("n_elites", 500, r"n_elites=500 must be in \[1, n_particles=200\]"),
    ("disagreement_penalty", -0.5, "disagreement_penalty=-0.5 must be finite and >= 0"),
    ("disagreement_penalty", float("nan"), "disagreement_penalty=nan must be finite and >= 0"),
])
def test_invalid_planner_values_name_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        paper_planner("cartpole").replace(**{field: value})


def test_settings_leave_out_a_zero_disagreement_penalty():
    """Stores made before the option existed keep their settings hashes."""
    cfg = paper_planner("cartpole")
    assert "disagreement_penalty" not in cfg.settings()
    assert cfg.settings() == {k: v for k, v in dataclasses.asdict(cfg).items() if k != "disagreement_penalty"}
    assert cfg.replace(disagreement_penalty=1.5).settings()["disagreement_penalty"] == 1.5


def test_disagreement_penalty_needs_member_returns():
    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.02, n_particles=8, n_elites=2, disagreement_penalty=1.0)
    planner = CEMPlanner(cfg, np.array([-1.0]), np.array([1.0]), n_envs=1)
    start = StartStates(torch.zeros(1, 1), np.zeros((1, 1)), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="disagreement_penalty > 0 needs per-member returns"):
        planner.plan(_QuadraticDynamics(0.6), start)
    task = get_task("cartpole-swingup")
    model = EnsembleMLP(task.obs_dim, task.act_dim, ensemble_size=2, hidden_layers=2, hidden_units=8,
                        activation="relu", head="deterministic", dt=0.01)
    planner = CEMPlanner(cfg, *task.action_bounds, n_envs=1)
    start = StartStates(torch.zeros(1, task.obs_dim), np.zeros((1, 1)), np.zeros((1, 1)))
    with pytest.raises(ValueError, match="member_mode 'random'"):  # torch's random mode computes every member
        planner.plan(TorchEnsembleDynamics(model, task, member_mode="random"), start)


def test_shift_by_one_control_point_moves_the_plan():
    cfg = PlannerConfig(horizon=0.5, plan_dt=0.01, cp_dt=0.1, n_particles=4, n_elites=2)
    p = CEMPlanner(cfg, np.array([-1.0]), np.array([1.0]), n_envs=2)
    p.mean = torch.linspace(-0.8, 0.8, 5).repeat(2, 1)[..., None]
    before = p.mean.clone()
    p.shift(0.1)
    torch.testing.assert_close(p.mean[:, :-1], before[:, 1:])
    torch.testing.assert_close(p.mean[:, -1], before[:, -1])  # the tail holds the last point


class _QuadraticDynamics:
    """Reward -(a - target)^2 per step; sequence 3 of every env diverges (NaN)."""

    plan_dt = 0.01

    def __init__(self, target):
        self.target = target

    def rollout(self, start, actions, *, need_obs=False):
        r = -((actions[..., 0] - self.target) ** 2)
        r[:, 3] = float("nan")
        return Rollout(rewards=r)


@pytest.mark.parametrize("execute", ["argmax", "mean"])
def test_planner_moves_toward_the_best_actions_and_skips_diverged_sequences(execute):
    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.02, n_particles=64, n_iterations=4, n_elites=8,
                        sigma=0.5, beta=1.0, execute=execute)
    planner = CEMPlanner(cfg, np.array([-1.0]), np.array([1.0]), n_envs=3, seed=1)
    dyn = _QuadraticDynamics(0.6)
    start = type("S", (), {"n_envs": 3})()
    res = planner.plan(dyn, start)
    assert res.actions.shape == (3, cfg.n_steps, 1)
    assert res.n_diverged.tolist() == [cfg.n_iterations] * 3
    assert torch.isfinite(res.expected_return).all()
    assert res.expected_rewards.shape == (3, cfg.n_steps)
    if execute == "argmax":  # the chosen plan's predicted rewards are those of its actions
        torch.testing.assert_close(res.expected_rewards, -((res.actions[..., 0] - 0.6) ** 2))
        torch.testing.assert_close(res.expected_return, res.expected_rewards.sum(-1))
    assert float((res.actions - 0.6).abs().mean()) < 0.2
    assert (res.actions.abs() <= 1.0).all()


def test_include_mean_evaluates_the_mean_unperturbed():
    cfg = PlannerConfig(horizon=0.1, plan_dt=0.01, cp_dt=0.02, n_particles=5, n_elites=2, sigma=1.0)
    p = CEMPlanner(cfg, np.array([-1.0, -2.0]), np.array([1.0, 2.0]), n_envs=2)
    p.mean[:] = 0.3
    cps = p.sample(p.mean, torch.full_like(p.mean, 1.0))
    assert cps.shape == (2, 5, cfg.n_control_points, 2)
    torch.testing.assert_close(cps[:, 0], p.mean)
    assert (cps[..., 0].abs() <= 1).all() and (cps[..., 1].abs() <= 2).all()


def _episode_reward(task, policy, n_steps, seed=0):
    env = task.make_env(seed)
    env.reset()
    n, dm_sub = task.substeps(task.control_dt), round(env.control_timestep() / task.physics_dt)
    total = 0.0
    for _ in range(n_steps):
        a = policy(env)
        step_physics(env, a, n, dm_sub, 0, task)
        total += float(task.reward(torch.tensor(task.observe_physics(env)), torch.tensor(a)))
    return total / n_steps


def test_small_budget_planner_beats_random_actions_on_cartpole():
    task = get_task("cartpole-swingup")
    cfg = paper_planner("cartpole").replace(n_particles=24, n_elites=3, replan_interval=0.02)
    agent = MPCAgent.true_model(task, n_envs=1, device="cpu", backend="mujoco-c", cfg=cfg)
    planned = _episode_reward(task, lambda env: agent.act([env], task.control_dt)[0], 250)
    rng = np.random.default_rng(0)
    rand = _episode_reward(task, lambda env: rng.uniform(-1, 1, 1), 250)
    assert planned > rand + 0.1, (planned, rand)
    assert agent.n_plans == 125


def test_agent_start_states_match_the_envs():
    task = get_task("walker-walk")
    envs = [task.make_env(s) for s in (0, 1)]
    for e in envs:
        e.reset()
    agent = MPCAgent.true_model(task, n_envs=2, device="cpu", backend="mujoco-c")
    s = agent.start_states(envs)
    ref = start_of(task, envs)
    np.testing.assert_array_equal(s.physics, ref.physics)
    torch.testing.assert_close(s.obs, ref.obs)
    with pytest.raises(ValueError, match="n_envs=2"):
        agent.start_states(envs[:1])


def test_held_action_is_the_time_weighted_mean_of_the_plan_steps_it_spans():
    from warpmb.agent import held_action
    a = torch.arange(2 * 6 * 2, dtype=torch.float64).reshape(2, 6, 2)
    # model step = control step: the plan's own step, as before
    torch.testing.assert_close(held_action(a, 0.02, 0.01, 0.01), a[:, 2])
    # a coarse model step covers the control step: that step
    torch.testing.assert_close(held_action(a, 0.01, 0.01, 0.04), a[:, 0])
    # a fine model step (walker at 0.005 s, control 0.01 s): the mean of the two it spans
    torch.testing.assert_close(held_action(a, 0.01, 0.01, 0.005), a[:, 2:4].mean(1))
    # 0.025 s steps, interval [0.02, 0.03): half of step 0 and half of step 1
    torch.testing.assert_close(held_action(a, 0.02, 0.01, 0.025), 0.5 * (a[:, 0] + a[:, 1]))
    # past the plan's end: its last step
    torch.testing.assert_close(held_action(a, 0.1, 0.01, 0.01), a[:, 5])
