"""What a disagreement penalty sees: an ensemble's predicted returns at states of a stored episode.

    python tools/plan_disagreement.py CHECKPOINT EPISODE.npz [--steps 5,100,400] [--warm 3] [--seed 0]
                                      [--gaussian-mean]

At each listed control step of the episode (an evaluation's ``episode_<i>.npz``; its stored
observation is the start state), plans ``--warm`` times with the checkpoint (the paper's CEM for the
task at the model's time step, torch backend, every member held fixed, as ``warpmb.evaluate`` does),
then rolls a fresh sample of the planner's sequences around that plan out and prints: the plan's
predicted return; over the samples, the members' mean return and the std across members (what
``--disagreement-penalty LAMBDA`` subtracts, times LAMBDA), with their ranges; their correlation; and
each member's mean return. A penalty can only steer a plan away from a region the model is wrong about
when the sequences predicted best there are the ones the members disagree on (correlation > 0).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def disagreement_at(dynamics, task, cfg, obs: np.ndarray, *, warm: int = 3, seed: int = 0) -> dict:
    """Planner samples' member returns at one observation.

    Args:
      dynamics: a learned ensemble behind the Dynamics protocol (member_mode "fixed").
      task: the Task; cfg: its PlannerConfig; obs: (obs_dim,) the start observation.
    Returns:
      plan_return: float, the predicted return of the plan after ``warm`` planning steps;
      member_returns: (E, P) numpy, per member and sampled sequence; returns: (P,) the planner's
        ranking returns of the same sequences (the members' mean).
    """
    import torch

    from warpmb.backends.protocol import StartStates
    from warpmb.planner import CEMPlanner, member_returns_of

    if warm < 1:
        raise ValueError(f"warm={warm} must be >= 1")
    start = StartStates(torch.tensor(obs[None], dtype=torch.float32), None, None)
    planner = CEMPlanner(cfg, *task.action_bounds, 1, seed=seed)
    for _ in range(warm):
        result = planner.plan(dynamics, start)
    cps = planner.sample(planner.mean, torch.full_like(planner.mean, cfg.sigma))
    rollout = dynamics.rollout(start, planner.to_actions(cps))
    return dict(plan_return=float(result.expected_return[0]),
                member_returns=member_returns_of(rollout)[:, 0].numpy().astype(np.float64),
                returns=rollout.rewards[0].sum(-1).numpy().astype(np.float64))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("episode", type=Path, help="an evaluation's episode_<i>.npz (its observations)")
    p.add_argument("--steps", default="5,100,400,800", help="control steps of the episode (default 5,100,400,800)")
    p.add_argument("--warm", type=int, default=3, help="planning steps at each state before sampling (default 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gaussian-mean", action="store_true", help="a stochastic checkpoint's mean model")
    args = p.parse_args(argv)
    from warpmb.backends import make_learned_dynamics
    from warpmb.config import paper_planner
    from warpmb.tasks import get_task
    from warpmb.train import load_checkpoint

    obs = np.load(args.episode)["observations"]
    try:
        steps = [int(s) for s in args.steps.split(",")]
    except ValueError:
        p.error(f"--steps {args.steps!r} must be comma-separated integers")
    bad = [s for s in steps if not 0 <= s < len(obs)]
    if bad:
        p.error(f"--steps {bad} outside the episode's 0..{len(obs) - 1}")
    if args.warm < 1:
        p.error(f"--warm {args.warm} must be >= 1")
    model, info = load_checkpoint(args.checkpoint, "cpu")
    if args.gaussian_mean:
        if not model.gaussian:
            p.error(f"--gaussian-mean needs a stochastic checkpoint; {args.checkpoint} is deterministic")
        model = model.mean_model()
    task = get_task(info["task"])
    cfg = paper_planner(task.domain).replace(plan_dt=float(info["dt"]))
    dynamics = make_learned_dynamics(model, task, "torch", seed=args.seed)
    for t in steps:
        d = disagreement_at(dynamics, task, cfg, obs[t], warm=args.warm, seed=args.seed + t)
        m = d["member_returns"]
        mean, std = m.mean(0), m.std(0)
        corr = float(np.corrcoef(mean, std)[0, 1]) if mean.std() > 0 and std.std() > 0 else float("nan")
        print(f"step {t}: obs[0] {obs[t, 0]:+.2f}; plan return {d['plan_return']:.2f}; samples: mean return "
              f"{mean.mean():.2f} [{mean.min():.2f}, {mean.max():.2f}], member std {std.mean():.3f} "
              f"[{std.min():.3f}, {std.max():.3f}], corr(mean, std) {corr:+.2f}; per member "
              + " ".join(f"{v:.2f}" for v in m.mean(1)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
