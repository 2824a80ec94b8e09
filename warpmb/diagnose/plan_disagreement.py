"""What a disagreement penalty sees: an ensemble's predicted returns at states of a stored episode.

    python -m warpmb.diagnose plan_disagreement CHECKPOINT EPISODE.npz [--steps 5,100,400] [--warm 3]
        [--seed 0] [--gaussian-mean] [--true [--eval-seed N] [--field NAME]]

At each listed control step of the episode (an evaluation's ``episode_<i>.npz``; its stored
observation is the start state), plans ``--warm`` times with the checkpoint (the paper's CEM for the
task at the model's time step, torch backend, every member held fixed, as ``warpmb.evaluate`` does),
then rolls a fresh sample of the planner's sequences around that plan out and prints: the plan's
predicted return; over the samples, the members' mean return and the std across members (what
``--disagreement-penalty LAMBDA`` subtracts, times LAMBDA), with their ranges; their correlation; and
each member's mean return. A penalty can only steer a plan away from a region the model is wrong about
when the sequences predicted best there are the ones the members disagree on (correlation > 0).

With ``--true`` the episode is replayed in its dm_control environment (the evaluation's seed from the
``summary.json`` beside the episode, or ``--eval-seed``; the replayed observations must match the
stored ones) and the same sampled sequences are rolled out from the true state with C MuJoCo: a second
line per step gives the correlations of the true return with the members' mean and std, and the true
return of the sequence a planner would rank first with a penalty of lambda in 0, 0.3, 1, 3 (whether
the sequences the members disagree on are in fact the better or the worse ones there); ``--field NAME``
adds a third line: the observation field NAME predicted and true along the sequence ranked first.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from . import prog


def disagreement_at(dynamics, task, cfg, obs: np.ndarray, *, warm: int = 3, seed: int = 0,
                    need_obs: bool = False) -> dict:
    """Planner samples' member returns at one observation.

    Args:
      dynamics: a learned ensemble behind the Dynamics protocol (member_mode "fixed").
      task: the Task; cfg: its PlannerConfig; obs: (obs_dim,) the start observation.
    Returns:
      plan_return: float, the predicted return of the plan after ``warm`` planning steps;
      member_returns: (E, P) numpy, per member and sampled sequence; returns: (P,) the planner's
        ranking returns of the same sequences (the members' mean); actions: (1, P, T, act_dim) torch,
        the sampled sequences; with ``need_obs``, obs: (P, T, obs_dim) numpy, the members' mean
        predicted observations.
    """
    import torch

    from ..backends.protocol import StartStates
    from ..planner import CEMPlanner, member_returns_of

    if warm < 1:
        raise ValueError(f"warm={warm} must be >= 1")
    start = StartStates(torch.tensor(obs[None], dtype=torch.float32), None, None)
    planner = CEMPlanner(cfg, *task.action_bounds, 1, seed=seed)
    for _ in range(warm):
        result = planner.plan(dynamics, start)
    cps = planner.sample(planner.mean, torch.full_like(planner.mean, cfg.sigma))
    actions = planner.to_actions(cps)
    rollout = dynamics.rollout(start, actions, need_obs=need_obs)
    out = dict(plan_return=float(result.expected_return[0]),
               member_returns=member_returns_of(rollout)[:, 0].numpy().astype(np.float64),
               returns=rollout.rewards[0].sum(-1).numpy().astype(np.float64), actions=actions)
    if need_obs:
        out["obs"] = rollout.obs[0].numpy().astype(np.float64)
    return out


PENALTIES = (0.0, 0.3, 1.0, 3.0)
"""The lambdas whose first-ranked sequence ``--true`` scores (the walker sweep's)."""


def replay_states(task, episode, seed: int, steps: list[int], atol: float = 1e-6) -> dict:
    """Replays a stored evaluation episode in its dm_control environment up to each of ``steps``.

    Args:
      task: the episode's Task; episode: its loaded ``episode_<i>.npz`` (index, qpos0, actions (T, A),
        observations (T + 1, obs_dim)); seed: the evaluation's seed; steps: control steps <= T.
    Returns:
      {step: (physics (nstate,), warmstart (nv,), obs (obs_dim,))}, the true states there.
    Raises:
      ValueError if the replay leaves the stored observations by more than ``atol``.
    """
    from ..backends.true_model import get_start_state
    from ..episodes import step_physics
    from ..evaluate import episode_seed

    env = task.make_env(episode_seed(seed, int(episode["index"])))
    env.reset()
    if not np.allclose(env.physics.data.qpos, episode["qpos0"], rtol=0, atol=atol):
        raise ValueError(f"seed {seed} does not reset episode {int(episode['index'])} to its stored qpos0; "
                         "pass the evaluation's --eval-seed")
    n_sub = task.substeps(task.control_dt, "control_dt")
    dm_sub = round(env.control_timestep() / task.physics_dt)
    out, physics_step, last = {}, 0, max(steps)
    for t in range(last + 1):
        obs = task.observe_physics(env)
        err = float(np.abs(obs - episode["observations"][t]).max())
        if err > atol:
            raise ValueError(f"the replay left the stored observations at step {t} by {err:.3g} (> {atol})")
        if t in steps:
            out[t] = (*get_start_state(env.physics.model.ptr, env.physics.data.ptr), obs)
        if t < last:
            physics_step, _ = step_physics(env, episode["actions"][t], n_sub, dm_sub, physics_step, task)
    return out


def true_rollout(true_model, state: tuple, actions) -> tuple[np.ndarray, np.ndarray]:
    """The true model's rollout of ``actions`` (1, P, T, act_dim) from ``state`` (one of ``replay_states``).

    Args:
      true_model: a true-model Dynamics (``make_true_dynamics("mujoco-c", task, plan_dt, "cpu")``).
    Returns:
      (returns (P,), observations (P, T, obs_dim)), float64.
    """
    import torch

    from ..backends.protocol import StartStates
    physics, warm, obs = state
    start = StartStates(torch.tensor(obs[None], dtype=torch.float32), physics[None], warm[None])
    rollout = true_model.rollout(start, actions, need_obs=True)
    return rollout.rewards[0].sum(-1).numpy().astype(np.float64), rollout.obs[0].numpy().astype(np.float64)


def first_ranked(mean: np.ndarray, std: np.ndarray, lam: float) -> int:
    """Index of the sequence the planner ranks first with penalty ``lam`` (non-finite scores last)."""
    score = mean - lam * std
    return int(np.argmax(np.where(np.isfinite(score), score, -np.inf)))


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog("plan_disagreement"), description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("episode", type=Path, help="an evaluation's episode_<i>.npz (its observations)")
    p.add_argument("--steps", default="5,100,400,800", help="control steps of the episode (default 5,100,400,800)")
    p.add_argument("--warm", type=int, default=3, help="planning steps at each state before sampling (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gaussian-mean", action="store_true", help="a stochastic checkpoint's mean model")
    p.add_argument("--true", action="store_true",
                   help="also score the samples with C MuJoCo from the replayed true state")
    p.add_argument("--eval-seed", type=int, default=None,
                   help="the evaluation's seed for --true (default: summary.json beside the episode)")
    p.add_argument("--field", default=None,
                   help="with --true: an observation field (e.g. walker's height) whose predicted and true "
                        "values along the lambda = 0 first-ranked sequence are printed")
    args = p.parse_args(argv)
    from ..backends import make_learned_dynamics, make_true_dynamics
    from ..config import paper_planner
    from ..tasks import get_task
    from ..train import load_checkpoint

    from ..storage import read_input

    def read_episode(path):
        with np.load(path) as z:
            ep = {k: z[k] for k in z.files}
        ep["observations"]  # (KeyError: not an evaluation episode)
        return ep
    try:
        episode = read_input(args.episode, read_episode, "episode")
        model, info = read_input(args.checkpoint, lambda c: load_checkpoint(c, "cpu"), "checkpoint")
    except ValueError as e:
        p.error(str(e))
    obs = episode["observations"]
    try:
        steps = [int(s) for s in args.steps.split(",")]
    except ValueError:
        p.error(f"--steps {args.steps!r} must be comma-separated integers")
    bad = [s for s in steps if not 0 <= s < len(obs)]
    if bad:
        p.error(f"--steps {bad} outside the episode's 0..{len(obs) - 1}")
    if args.warm < 1:
        p.error(f"--warm {args.warm} must be >= 1")
    if args.gaussian_mean:
        if not model.gaussian:
            p.error(f"--gaussian-mean needs a stochastic checkpoint; {args.checkpoint} is deterministic")
        model = model.mean_model()
    task = get_task(info["task"])
    cfg = paper_planner(task.domain).replace(plan_dt=float(info["dt"]))
    if args.eval_seed is not None and not args.true:
        p.error("--eval-seed needs --true")
    if args.eval_seed is not None and args.eval_seed < 0:
        p.error(f"--eval-seed {args.eval_seed} must be >= 0")
    if args.field is not None:
        if not args.true:
            p.error("--field needs --true")
        try:
            field = task.obs_slice(args.field)
        except KeyError as e:
            p.error(f"--field {args.field!r}: {e.args[0]}")
    states = None
    if args.true:
        summary_path = args.episode.parent / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
        if summary.get("task", task.name) != task.name:  # a transfer evaluation: its own task's reward
            p.error(f"--true: {args.episode} was evaluated on {summary['task']}, the checkpoint models "
                    f"{task.name}; the true returns would use the wrong reward")
        seed = args.eval_seed if args.eval_seed is not None else summary.get("seed")
        if seed is None:
            p.error(f"--true needs --eval-seed: no seed in {summary_path}")
        missing = [k for k in ("index", "qpos0", "actions") if k not in episode]
        if missing:
            p.error(f"--true: {args.episode} lacks {missing}; it needs an evaluation's episode_<i>.npz")
        try:
            states = replay_states(task, episode, int(seed), steps)
        except ValueError as e:
            p.error(f"--true cannot replay {args.episode}: {e}")
        true_model = make_true_dynamics("mujoco-c", task, cfg.plan_dt, "cpu")
    dynamics = make_learned_dynamics(model, task, "torch", seed=args.seed)
    for t in steps:
        d = disagreement_at(dynamics, task, cfg, obs[t], warm=args.warm, seed=args.seed + t,
                            need_obs=args.field is not None)
        m = d["member_returns"]
        mean, std = m.mean(0), m.std(0)
        print(f"step {t}: obs[0] {obs[t, 0]:+.2f}; plan return {d['plan_return']:.2f}; samples: mean return "
              f"{mean.mean():.2f} [{mean.min():.2f}, {mean.max():.2f}], member std {std.mean():.3f} "
              f"[{std.min():.3f}, {std.max():.3f}], corr(mean, std) {_corr(mean, std):+.2f}; per member "
              + " ".join(f"{v:.2f}" for v in m.mean(1)))
        if states is not None:
            true, true_obs = true_rollout(true_model, states[t], d["actions"])
            firsts = " ".join(f"{lam:g}: {true[first_ranked(mean, std, lam)]:.2f}" for lam in PENALTIES)
            print(f"  true: return {true.mean():.2f} [{true.min():.2f}, {true.max():.2f}], corr(true, mean) "
                  f"{_corr(true, mean):+.2f}, corr(true, std) {_corr(true, std):+.2f}; true return of the "
                  f"sequence ranked first with lambda {firsts}")
            if args.field is not None:
                i, n = first_ranked(mean, std, 0.0), true_obs.shape[1]
                at = sorted({max(n // 5, 1), max(n // 2, 1), n})
                val = lambda o: " / ".join(f"{o[i, k - 1, field].mean():.2f}" for k in at)  # noqa: E731
                print(f"  {args.field} (mean over its dims) now {obs[t, field].mean():.2f}; after steps "
                      f"{' / '.join(map(str, at))} of the lambda 0 first-ranked sequence: predicted "
                      f"{val(d['obs'])}, true {val(true_obs)}; highest at the end over the samples: predicted "
                      f"{d['obs'][:, -1, field].mean(-1).max():.2f}, true {true_obs[:, -1, field].mean(-1).max():.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
