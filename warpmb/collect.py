"""Collects the datasets of five competence levels for a task.

    python -m warpmb.collect --task walker-walk --out data/walker-walk            # 5 x 100 episodes

The paper recorded five snapshots of a learning agent (MPO). Here the levels come from the true
model's MPC agent instead, so that no RL agent has to be trained first; competence rises with the
planning budget and falls with the noise added to the executed actions:

    level 0: uniform random actions (held for a control step); with ``--random-actions smooth``
             the planner's own samples from a zero mean instead (colored noise over control points,
             interpolated and clipped, a fresh sample every planning horizon)
    level 1:   8 particles, action noise std 0.8 of the half range
    level 2:  24 particles, noise 0.5
    level 3:  64 particles, noise 0.25
    level 4: the paper's MPC settings, no noise

With ``--action-noise colored`` the noisy levels 1-3 perturb the planner's actions with colored noise
of the same std instead of white noise: the planner's beta over each planning horizon's control steps
(a fresh sample every horizon), so a perturbation pushes one way for a good part of a horizon.

Episodes are recorded at the task's ``base_dt`` (0.005 s for walker and humanoid, 0.01 s otherwise)
so models can be trained at multiples of it. Each level is written atomically when done; finished
batches of a level are kept under ``DIR/.parts`` so a killed run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import storage
from .agent import MPCAgent
from .backends import TRUE_BACKENDS, default_true_backend, make_true_dynamics
from .config import paper_planner
from .data import Episodes, load_level, save_level, write_meta
from .devices import device_name, resolve_device
from .episodes import run_episodes
from .tasks import TASK_NAMES, Task, get_task


@dataclass(frozen=True)
class LevelRule:
    """How one competence level acts: random, or the MPC agent with a particle budget and action noise."""

    random: bool = False
    particles: int | None = None  #: None = the paper's count
    noise: float = 0.0  #: std of the Gaussian action noise, in units of half the action range


LEVELS: dict[int, LevelRule] = {
    0: LevelRule(random=True),
    1: LevelRule(particles=8, noise=0.8),
    2: LevelRule(particles=24, noise=0.5),
    3: LevelRule(particles=64, noise=0.25),
    4: LevelRule(),
}


RANDOM_ACTIONS = ("uniform", "smooth")
"""How the random levels act: i.i.d. uniform per control step, or the CEM planner's sampling distribution."""

ACTION_NOISE = ("gaussian", "colored")
"""How the noisy MPC levels perturb the planner's actions: white or colored Gaussian noise per control step."""


def colored_action_noise(task: Task, n_envs: int, n_steps: int, seed: int) -> np.ndarray:
    """Unit-variance colored Gaussian noise per control step, for the noisy MPC levels.

    Each planning horizon of the episode (``horizon / control_dt`` control steps, walker 50) is one
    independent sequence of ``colored_noise`` with the task's planner beta, drawn separately for every
    environment and action dimension.

    Returns:
      (n_envs, n_steps, act_dim) float64 noise, every entry N(0, 1).
    """
    from .colored_noise import colored_noise

    base = paper_planner(task.domain)
    win = max(1, round(base.horizon / task.control_dt))
    n_win = math.ceil(n_steps / win)
    g = torch.Generator().manual_seed(seed)
    z = colored_noise((n_envs, task.act_dim, n_win, win), base.beta, generator=g, dtype=torch.float64)
    return z.permute(0, 2, 3, 1).reshape(n_envs, n_win * win, task.act_dim)[:, :n_steps].numpy()


def smooth_random_actions(task: Task, n_envs: int, n_steps: int, seed: int) -> np.ndarray:
    """Random action sequences distributed as the task's CEM planner samples them around a zero mean.

    Each planning horizon of the episode is one independent sample of ``CEMPlanner.sample`` (colored
    noise of the planner's beta and sigma over its control points, clipped to the bounds) interpolated
    to the planner's steps, each step's action held over its control steps as the MPC agent executes
    it: every horizon looks like a sequence the planner would try from a cold start. (The action jumps
    from one horizon's sample to the next.)

    Returns:
      (n_envs, n_steps, act_dim) float64 actions.
    """
    from .planner import CEMPlanner

    base = paper_planner(task.domain)
    n_plan, n_ctrl = task.substeps(base.plan_dt, "plan_dt"), task.substeps(task.control_dt, "control_dt")
    if n_plan % n_ctrl:
        raise ValueError(f"{task.name}'s plan_dt={base.plan_dt} s is not a multiple of its control_dt={task.control_dt} s")
    hold = n_plan // n_ctrl
    n_win = max(1, math.ceil(n_steps * task.control_dt / base.horizon - 1e-9))  # horizons covering the episode
    cfg = base.replace(n_particles=n_win, n_elites=1, include_mean=False)
    lo, hi = task.action_bounds
    planner = CEMPlanner(cfg, lo, hi, n_envs, seed=seed)
    mean = torch.zeros(n_envs, cfg.n_control_points, task.act_dim)
    acts = planner.to_actions(planner.sample(mean, torch.full_like(mean, cfg.sigma)))  # (B, n_win, T, A)
    acts = acts.repeat_interleave(hold, dim=2)  # (B, n_win, T * hold, A) per control step
    return acts.reshape(n_envs, -1, task.act_dim)[:, :n_steps].double().numpy()


def level_reset(seed: int, level: int, index: int) -> np.random.RandomState:
    """Reset distribution of episode ``index`` of ``level``."""
    return np.random.RandomState([seed, level, index])


def collect_batch(task: Task, rule: LevelRule, level: int, indices: list[int], seed: int, max_steps: int,
                  device: torch.device, backend: str, progress: bool,
                  random_actions: str = "uniform", action_noise: str = "gaussian") -> tuple[Episodes, np.ndarray]:
    """Episodes ``indices`` of a level, side by side; returns them and their dm_control returns."""
    envs = [task.make_env(level_reset(seed, level, i)) for i in indices]
    for e in envs:
        e.reset()
    lo, hi = task.action_bounds
    rng = np.random.default_rng([seed, level, indices[0]])
    torch_seed = seed * 7919 + level * 104729 + indices[0]  # the batch's torch sampler (planner noise)
    if rule.random and random_actions == "smooth":
        seq = smooth_random_actions(task, len(envs), max_steps, torch_seed)
        step = iter(range(max_steps))
        policy = lambda es: seq[:, next(step)]  # noqa: E731
    elif rule.random:
        policy = lambda es: rng.uniform(lo, hi, (len(es), task.act_dim))  # noqa: E731
    else:
        cfg = paper_planner(task.domain)
        if rule.particles is not None:
            cfg = cfg.replace(n_particles=rule.particles, n_elites=max(2, rule.particles // 10))
        dyn = make_true_dynamics(backend, task, cfg.plan_dt, device)
        agent = MPCAgent(task, cfg, dyn, len(envs), device, seed=torch_seed)
        half = (hi - lo) / 2
        if action_noise == "colored" and rule.noise > 0:
            noise = colored_action_noise(task, len(envs), max_steps, torch_seed + 1)
            step = iter(range(max_steps))
            draw = lambda shape: noise[:, next(step)]  # noqa: E731
        else:
            draw = rng.standard_normal

        def policy(es):
            a = agent.act(es, task.control_dt)
            return np.clip(a + rule.noise * half * draw(a.shape), lo, hi)

    rec = task.substeps(task.base_dt, "base_dt")
    tr = run_episodes(task, envs, policy, max_steps, record_substeps=rec, progress=progress,
                      desc=f"{task.name} level {level} episodes {indices[0]}-{indices[-1]}")
    f = np.float32
    ep = Episodes(tr.obs.astype(f), tr.actions.astype(f), tr.rewards.astype(f), tr.qpos, tr.qvel)
    return ep, tr.dmc_rewards.sum(1)


def collect_level(task: Task, level: int, n_episodes: int, *, out: Path, seed: int, max_steps: int, n_envs: int,
                  device: torch.device, backend: str, progress: bool = True, random_actions: str = "uniform",
                  action_noise: str = "gaussian") -> dict:
    """Collects (or resumes) one level and writes ``out/level_<level>.npz``; returns its metadata."""
    if random_actions not in RANDOM_ACTIONS:
        raise ValueError(f"random_actions={random_actions!r}; allowed: {', '.join(RANDOM_ACTIONS)}")
    if action_noise not in ACTION_NOISE:
        raise ValueError(f"action_noise={action_noise!r}; allowed: {', '.join(ACTION_NOISE)}")
    rule = LEVELS[level]
    settings = dict(task=task.name, level=level, rule=dataclasses.asdict(rule), seed=seed, max_steps=max_steps,
                    n_episodes=n_episodes, base_dt=task.base_dt, backend=None if rule.random else backend)
    if rule.random and random_actions != "uniform":  # uniform levels keep the hashes they always had
        settings["random_actions"] = random_actions
    if rule.noise > 0 and action_noise != "gaussian":  # (likewise the white-noise levels)
        settings["action_noise"] = action_noise
    h = storage.settings_hash(settings)
    final = out / f"level_{level}.npz"
    if final.exists():
        with np.load(final) as z:
            meta = json.loads(str(z["meta"]))
        if meta.get("settings_hash") == h:
            print(f"warpmb: level {level} already collected in {final}", file=sys.stderr)
            return meta
    parts_dir = out / ".parts" / f"level_{level}"
    parts, dmc = [], []
    t0 = time.perf_counter()
    for start in range(0, n_episodes, n_envs):
        idx = list(range(start, min(start + n_envs, n_episodes)))
        part = parts_dir / f"part_{start}.npz"
        ep = None
        if part.exists():
            try:
                with np.load(part) as z:
                    if str(z["settings_hash"]) == h:
                        ep = load_level(part, task.name, task.base_dt)
                        d = z["dmc_returns"]
            except ValueError:
                ep = None  # a corrupt part is collected again
        if ep is None:
            ep, d = collect_batch(task, rule, level, idx, seed, max_steps, device, backend, progress, random_actions,
                               action_noise)
            storage.save_npz(part, settings_hash=h, dmc_returns=d,
                             meta=json.dumps(dict(task=task.name, base_dt=task.base_dt)),
                             **{k: getattr(ep, k) for k in ("obs", "actions", "rewards", "qpos", "qvel")})
        parts.append(ep)
        dmc.append(d)
    ep = Episodes.concat(parts)
    returns = ep.returns()
    meta = dict(settings, settings_hash=h, returns=returns.tolist(), dmc_returns=np.concatenate(dmc).tolist(),
                return_min=float(returns.min()), return_mean=float(returns.mean()), return_max=float(returns.max()),
                wall_time_s=time.perf_counter() - t0, device=str(device), device_name=device_name(device),
                versions=storage.versions(), date=time.strftime("%Y-%m-%d"))
    save_level(out, task.name, task.base_dt, level, ep, meta)
    shutil.rmtree(parts_dir, ignore_errors=True)
    print(f"warpmb: level {level}: normalized return min / mean / max {returns.min():.1f} / {returns.mean():.1f} "
          f"/ {returns.max():.1f}", file=sys.stderr)
    return meta


def present_level_metas(out: Path) -> dict[str, dict]:
    """{level: metadata} of every ``level_<k>.npz`` in ``out`` (as written by collect_level)."""
    metas = {}
    for f in sorted(out.glob("level_*.npz")):
        with np.load(f) as z:
            m = json.loads(str(z["meta"]))
        metas[str(m["level"])] = m
    return metas


def parse_levels(text: str) -> list[int]:
    try:
        levels = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--levels {text!r} must be a comma-separated list of levels from {sorted(LEVELS)}") from None
    bad = [lv for lv in levels if lv not in LEVELS]
    if bad or not levels or len(set(levels)) != len(levels):
        raise ValueError(f"--levels {text!r}: each of {sorted(LEVELS)} at most once")
    return levels


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.collect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of: {', '.join(TASK_NAMES)}")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--episodes", type=int, default=500, help="episodes over all levels (split evenly)")
    p.add_argument("--levels", default="0,1,2,3,4")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default: full)")
    p.add_argument("--envs", type=int, default=None, help="episodes side by side (default: 100 on CUDA, 1 on CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--backend", default=None, help=f"true-model backend: {', '.join(TRUE_BACKENDS)}")
    p.add_argument("--random-actions", default="uniform",
                   help=f"how the random level 0 acts: {' or '.join(RANDOM_ACTIONS)} (default uniform; a level "
                        "collected with the other is collected again)")
    p.add_argument("--action-noise", default="gaussian",
                   help=f"how the noisy MPC levels 1-3 perturb the planner's actions: {' or '.join(ACTION_NOISE)} "
                        "(default gaussian, white per control step)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        task = get_task(args.task)
        levels = parse_levels(args.levels)
        if args.episodes < len(levels) or args.episodes % len(levels):
            raise ValueError(f"--episodes {args.episodes} must be a positive multiple of the {len(levels)} levels")
        for name in ("max_steps", "envs"):
            v = getattr(args, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} {v} must be >= 1")
        if args.random_actions not in RANDOM_ACTIONS:
            raise ValueError(f"--random-actions {args.random_actions!r} is not known; allowed: "
                             f"{', '.join(RANDOM_ACTIONS)}")
        if args.random_actions != "uniform" and not any(LEVELS[lv].random for lv in levels):
            raise ValueError(f"--random-actions {args.random_actions} acts on the random level 0, which "
                             f"--levels {args.levels} leaves out")
        if args.action_noise not in ACTION_NOISE:
            raise ValueError(f"--action-noise {args.action_noise!r} is not known; allowed: {', '.join(ACTION_NOISE)}")
        if args.action_noise != "gaussian" and not any(LEVELS[lv].noise > 0 for lv in levels):
            raise ValueError(f"--action-noise {args.action_noise} acts on the noisy levels 1-3, which "
                             f"--levels {args.levels} leaves out")
        device = resolve_device(args.device)
        backend = args.backend or default_true_backend(device)
        if backend not in TRUE_BACKENDS:
            raise ValueError(f"--backend {backend!r} is not known; allowed: {', '.join(TRUE_BACKENDS)}")
    except ValueError as e:
        p.error(str(e))
    per_level = args.episodes // len(levels)
    n_envs = args.envs or (100 if device.type == "cuda" else 1)
    max_steps = args.max_steps or task.episode_steps
    args.out.mkdir(parents=True, exist_ok=True)
    mine = {}
    for lv in levels:
        mine[lv] = collect_level(task, lv, per_level, out=args.out, seed=args.seed, max_steps=max_steps,
                                 n_envs=min(n_envs, per_level), device=device, backend=backend,
                                 progress=not args.no_progress, random_actions=args.random_actions,
                                 action_noise=args.action_noise)
    # meta.json lists every level in DIR, read back from the level files themselves, so processes that
    # collect different levels into one DIR at the same time leave a complete meta.json behind.
    with storage.file_lock(args.out / ".meta.lock"):  # list the level files and write meta.json as one step
        metas = present_level_metas(args.out)
        write_meta(args.out, task.name, task.base_dt, dict(levels=metas, level_rules={str(k): dataclasses.asdict(v)
                                                                                      for k, v in LEVELS.items()}))
    summary = {lv: {k: mine[lv][k] for k in ("return_min", "return_mean", "return_max", "n_episodes")}
               for lv in levels}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
