"""Collects the datasets of five competence levels for a task.

    python -m warpmb.collect --task walker-walk --out data/walker-walk            # 5 x 100 episodes
    python -m warpmb.collect --task walker-walk --source mpc --out data/walker-walk

The paper recorded five snapshots of a learning agent (MPO). The default source, ``learner``
(warpmb.learner), is this project's own learning agent: round 0 acts with the planner's smooth random
samples, round k trains an ensemble on rounds 0 .. k-1 and collects with the CEM agent planning on it.
At equal transitions its data gave the best deterministic ensemble on walker-walk and cartpole-swingup
and, within the seed spread, on finger-spin (docs/results.md, the data-source ablation). ``mpc`` takes the levels
from the true model's MPC agent instead, no agent trained first (the rule of the ablations' datasets);
competence rises with the planning budget and falls with the noise added to the executed actions:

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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import storage
from .agent import MPCAgent
from .backends import LEARNED_IMPLS, TRUE_BACKENDS, default_true_backend, make_true_dynamics
from .config import default_elites, paper_planner
from .coverage import flat_levels, level_coverage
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
                  random_actions: str = "uniform", action_noise: str = "gaussian",
                  make_agent: Callable[[int, int], MPCAgent] | None = None) -> tuple[Episodes, np.ndarray]:
    """Episodes ``indices`` of a level, side by side; returns them and their dm_control returns.

    The level acts by ``rule``: random, or an MPC agent whose actions get ``rule.noise``. The agent is
    the true model's at ``rule.particles`` unless ``make_agent(n_envs, torch_seed)`` builds another
    (the learner's rounds: the planner on a learned ensemble).
    """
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
        if make_agent is not None:
            agent = make_agent(len(envs), torch_seed)
        else:
            cfg = paper_planner(task.domain)
            if rule.particles is not None:
                cfg = cfg.replace(n_particles=rule.particles, n_elites=default_elites(rule.particles, cfg.n_elites))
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


def level_settings(task: Task, level: int, rule: LevelRule, *, seed: int, max_steps: int, n_episodes: int,
                   backend: str, random_actions: str = "uniform", action_noise: str = "gaussian") -> dict:
    """What decides a level's episodes (its settings hash): the task, the rule and the budget."""
    settings = dict(task=task.name, level=level, rule=dataclasses.asdict(rule), seed=seed, max_steps=max_steps,
                    n_episodes=n_episodes, base_dt=task.base_dt, backend=None if rule.random else backend)
    if rule.random and random_actions != "uniform":  # uniform levels keep the hashes they always had
        settings["random_actions"] = random_actions
    if rule.noise > 0 and action_noise != "gaussian":  # (likewise the white-noise levels)
        settings["action_noise"] = action_noise
    return settings


def _read_level(file: Path) -> dict:
    """A level file's metadata, its arrays read through once (a truncated member fails here, not later)."""
    with np.load(file) as z:
        for k in z.files:
            z[k]
        meta = json.loads(str(z["meta"]))
    if not isinstance(meta, dict):
        raise ValueError("its metadata is not a JSON object")
    return meta


def read_level_meta(file: Path) -> dict | None:
    """The metadata stored in a level file; None where there is none, or a damaged one, which is moved
    aside (storage.set_aside) so that the level is collected again."""
    return storage.read_or_set_aside(file, _read_level)


def _read_part(part: Path) -> dict:
    """A part file's arrays (KeyError where one is missing)."""
    with np.load(part) as z:
        d = {k: z[k] for k in z.files}
    for k in ("settings_hash", "dmc_returns", "obs", "actions", "rewards", "qpos", "qvel"):
        if k not in d:
            raise KeyError(f"no {k!r} array")
    return dict(d, settings_hash=str(d["settings_hash"]))


def finished_level(task: Task, out: Path, level: int, settings_hash: str, n_envs: int) -> dict | None:
    """The metadata of ``out/level_<level>.npz`` when it was collected with ``settings_hash`` (its coverage
    added where it predates coverage), else None: the level is to be collected."""
    final = out / f"level_{level}.npz"
    meta = read_level_meta(final) if final.exists() else None
    if meta is None or meta.get("settings_hash") != settings_hash:
        return None
    print(f"warpmb: level {level} already collected in {final}", file=sys.stderr)
    if meta.get("n_envs") not in (None, n_envs):
        print(f"warpmb: note: level {level} was collected {meta['n_envs']} episodes at a time, this run "
              f"would take {n_envs} (which seeds the random streams); kept as it is", file=sys.stderr)
    if "coverage" not in meta:  # a level collected before coverage was recorded
        ep = load_level(final, task.name, task.base_dt)
        meta["coverage"] = level_coverage(task, ep.obs, ep.qpos, ep.rewards, task.base_dt)
    return meta


def collect_level(task: Task, level: int, n_episodes: int, *, out: Path, seed: int, max_steps: int, n_envs: int,
                  device: torch.device, backend: str, progress: bool = True, random_actions: str = "uniform",
                  action_noise: str = "gaussian", rule: LevelRule | None = None, settings: dict | None = None,
                  make_agent: Callable[[int, int], MPCAgent] | None = None, extra_meta: dict | None = None) -> dict:
    """Collects (or resumes) one level and writes ``out/level_<level>.npz``; returns its metadata.

    ``rule`` defaults to ``LEVELS[level]`` and ``settings`` (what the settings hash covers) to
    ``level_settings``; the learner passes its own for its rounds, with ``make_agent`` and the round's
    ``extra_meta`` (its model). The metadata holds the level's coverage (``warpmb.coverage``).
    """
    if random_actions not in RANDOM_ACTIONS:
        raise ValueError(f"random_actions={random_actions!r}; allowed: {', '.join(RANDOM_ACTIONS)}")
    if action_noise not in ACTION_NOISE:
        raise ValueError(f"action_noise={action_noise!r}; allowed: {', '.join(ACTION_NOISE)}")
    rule = LEVELS[level] if rule is None else rule
    if settings is None:
        settings = level_settings(task, level, rule, seed=seed, max_steps=max_steps, n_episodes=n_episodes,
                                  backend=backend, random_actions=random_actions, action_noise=action_noise)
    h = storage.settings_hash(settings)
    meta = finished_level(task, out, level, h, n_envs)
    if meta is not None:
        return meta
    parts_dir = out / ".parts" / f"level_{level}"
    parts, dmc, walls = [], [], {}
    for start in range(0, n_episodes, n_envs):
        idx = list(range(start, min(start + n_envs, n_episodes)))
        part = parts_dir / f"part_{start}.npz"
        ep = None
        z = storage.read_or_set_aside(part, _read_part)
        # a part of this level's settings, collected in a batch of the same episodes (--envs seeds the batch)
        if (z is not None and z["settings_hash"] == h and len(z["dmc_returns"]) == len(idx)
                and ("episodes" not in z or z["episodes"].tolist() == idx)):
            ep = Episodes(*(z[k] for k in ("obs", "actions", "rewards", "qpos", "qvel")))
            d = z["dmc_returns"]
            run = str(z["run_id"]) if "run_id" in z else None
            walls[run] = walls.get(run, 0.0) + (float(z["wall_s"]) if "wall_s" in z else 0.0)
        if ep is None:
            t0 = time.perf_counter()
            ep, d = collect_batch(task, rule, level, idx, seed, max_steps, device, backend, progress, random_actions,
                                  action_noise, make_agent)
            dt = time.perf_counter() - t0
            walls[storage.RUN_ID] = walls.get(storage.RUN_ID, 0.0) + dt
            storage.save_npz(part, settings_hash=h, dmc_returns=d, episodes=np.array(idx), wall_s=dt,
                             run_id=storage.RUN_ID, meta=json.dumps(dict(task=task.name, base_dt=task.base_dt)),
                             **{k: getattr(ep, k) for k in ("obs", "actions", "rewards", "qpos", "qvel")})
        parts.append(ep)
        dmc.append(d)
    ep = Episodes.concat(parts)
    returns = ep.returns()
    cov = level_coverage(task, ep.obs, ep.qpos, ep.rewards, task.base_dt)
    meta = dict(settings, settings_hash=h, returns=returns.tolist(), dmc_returns=np.concatenate(dmc).tolist(),
                return_min=cov["return_min"], return_mean=cov["return_mean"], return_max=cov["return_max"],
                coverage=cov, wall_time_s=float(sum(walls.values())), wall_time_runs_s=list(walls.values()),
                n_envs=n_envs, device=str(device),
                device_name=device_name(device), versions=storage.versions(), date=time.strftime("%Y-%m-%d"),
                **(extra_meta or {}))
    save_level(out, task.name, task.base_dt, level, ep, meta)
    shutil.rmtree(parts_dir, ignore_errors=True)
    print(f"warpmb: level {level}: {describe_coverage(cov)}", file=sys.stderr)
    return meta


def describe_coverage(cov: dict) -> str:
    """One line of a level's coverage statistics."""
    text = f"normalized return min / mean / max {cov['return_min']:.1f} / {cov['return_mean']:.1f} / {cov['return_max']:.1f}"
    if "lying_share" in cov:
        text += f"; torso below 0.8 m {100 * cov['lying_share']:.1f}% of steps, {cov['getups']} get-ups, {cov['falls']} falls"
    if "contact_share" in cov:
        text += f"; tip on the spinner {100 * cov['contact_share']:.1f}% of steps"
    return text


def present_level_metas(out: Path) -> dict[str, dict]:
    """{level: metadata} of every readable ``level_<k>.npz`` in ``out`` (as written by collect_level)."""
    metas = {}
    for f in sorted(out.glob("level_*.npz")):
        m = read_level_meta(f)
        if m is not None:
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


SOURCES = ("mpc", "learner", "mpc-starts")
"""Where a dataset's levels come from: the true model's MPC agent made weaker (``LEVELS``), the learning
agent's rounds (``warpmb.learner``), or the MPC levels spent on STARTS_FACTOR times as many episodes of
1 / STARTS_FACTOR the length (as many transitions, more random starts: more falls and get-ups)."""
STARTS_FACTOR = 4


def source_budget(source: str, episodes_per_level: int, max_steps: int) -> tuple[int, int]:
    """(episodes per level, control steps per episode) that ``source`` collects for a budget of
    ``episodes_per_level`` episodes of ``max_steps`` steps (the same transitions for every source)."""
    if source not in SOURCES:
        raise ValueError(f"--source {source!r} is not known; allowed: {', '.join(SOURCES)}")
    if source == "mpc-starts":
        if max_steps < STARTS_FACTOR:
            raise ValueError(f"--source mpc-starts splits episodes into {STARTS_FACTOR}; --max-steps {max_steps} "
                             f"must be >= {STARTS_FACTOR}")
        return episodes_per_level * STARTS_FACTOR, max_steps // STARTS_FACTOR
    return episodes_per_level, max_steps


def collect_dataset(task: Task, out: Path, *, levels: list[int], episodes_per_level: int, source: str = "mpc",
                    max_steps: int | None = None, seed: int = 0, device: torch.device | str = "cpu",
                    n_envs: int | None = None, backend: str | None = None, random_actions: str = "uniform",
                    action_noise: str = "gaussian", learner=None, progress: bool = True) -> dict:
    """Collects (or resumes) the levels of a dataset from ``source`` into ``out`` and writes its meta.json.

    Args:
      levels: the levels to collect (the learner's must be rounds 0 .. n-1).
      episodes_per_level, max_steps: the budget (``source_budget`` reshapes it for mpc-starts; None
        steps: the task's full episode).
      n_envs: episodes side by side (default 100 on CUDA, 1 on the CPU).
      backend: the true model of the MPC levels (default: the device's best).
      learner: a warpmb.learner.LearnerConfig for ``source="learner"`` (None: its defaults).

    Returns:
      the summary: per level its episode count and coverage, and ``flat_levels``, the pairs of levels
      whose mean returns lie within 5% of each other.

    Raises:
      ValueError: a bad argument (naming it); warpmb.train.TrainingDiverged: a learner round's model
      diverged (the rounds before it are kept).
    """
    device = torch.device(device)
    max_steps = task.episode_steps if max_steps is None else max_steps
    per_level, steps = source_budget(source, episodes_per_level, max_steps)
    backend = backend or default_true_backend(device)
    if backend not in TRUE_BACKENDS:
        raise ValueError(f"--backend {backend!r} is not known; allowed: {', '.join(TRUE_BACKENDS)}")
    if source == "learner" and sorted(levels) != list(range(len(levels))):
        raise ValueError(f"--source learner collects rounds in order: --levels must be 0,1,...,n-1, "
                         f"not {','.join(map(str, levels))} (--source mpc collects any levels)")
    n_envs = min(n_envs or (100 if device.type == "cuda" else 1), per_level)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(out=out, seed=seed, max_steps=steps, n_envs=n_envs, device=device, progress=progress)
    mine: dict[int, dict] = {}
    try:
        if source == "learner":
            from .learner import LearnerConfig, collect_round
            learner = learner or LearnerConfig()
            for lv in sorted(levels):
                if lv == 0:  # smooth random actions (the same level as the mpc source's smooth level 0)
                    mine[0] = collect_level(task, 0, per_level, backend=backend, random_actions="smooth", **common)
                else:
                    mine[lv] = collect_round(task, lv, per_level, learner=learner,
                                             previous=[mine[j]["settings_hash"] for j in range(lv)], **common)
        else:
            for lv in levels:
                mine[lv] = collect_level(task, lv, per_level, backend=backend, random_actions=random_actions,
                                         action_noise=action_noise, **common)
    finally:  # meta.json lists the levels there are, also when a learner round diverged
        # meta.json lists every level in DIR, read back from the level files themselves, so processes that
        # collect different levels into one DIR at the same time leave a complete meta.json behind.
        with storage.file_lock(out / ".meta.lock"):  # list the level files and write meta.json as one step
            meta = dict(levels=present_level_metas(out), source=source,
                        level_rules={str(k): dataclasses.asdict(v) for k, v in LEVELS.items()})
            if source == "learner":
                meta["learner"] = (learner or LearnerConfig()).settings()
            write_meta(out, task.name, task.base_dt, meta)
    summary = {str(lv): dict(n_episodes=m["n_episodes"], max_steps=m["max_steps"],
                             **(m.get("coverage") or level_coverage_of(task, out, lv))) for lv, m in mine.items()}
    flat = flat_levels({lv: m["return_mean"] for lv, m in mine.items()})
    for a, b in flat:
        print(f"warpmb: levels {a} and {b} do not spread: mean returns {mine[a]['return_mean']:.1f} and "
              f"{mine[b]['return_mean']:.1f} lie within 5% of each other", file=sys.stderr)
    return dict(task=task.name, source=source, out=str(out), levels=summary, flat_levels=[list(p) for p in flat])


def level_coverage_of(task: Task, out: Path, level: int) -> dict:
    """Coverage of a level file (for a level collected before coverage was recorded)."""
    ep = load_level(Path(out) / f"level_{level}.npz", task.name, task.base_dt)
    return level_coverage(task, ep.obs, ep.qpos, ep.rewards, task.base_dt)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v} must be >= 1")
    return v


def _net(text: str) -> tuple[int, int]:
    try:
        layers, units = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give LAYERSxUNITS, e.g. 3x256") from None
    return layers, units


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.collect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of: {', '.join(TASK_NAMES)}")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--source", default="learner",
                   help=f"where the levels come from: {', '.join(SOURCES)} (default learner: the learning agent's "
                        "rounds, warpmb.learner; mpc: the true model's MPC agent made weaker, the rule of the "
                        f"ablations' datasets; mpc-starts: the mpc levels as {STARTS_FACTOR}x the episodes of "
                        f"1/{STARTS_FACTOR} the length)")
    p.add_argument("--episodes", type=int, default=500, help="episodes over all levels (split evenly)")
    p.add_argument("--levels", default="0,1,2,3,4")
    p.add_argument("--max-steps", type=int, default=None, help="control steps per episode (default: full)")
    p.add_argument("--envs", type=int, default=None, help="episodes side by side (default: 100 on CUDA, 1 on CPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--backend", default=None, help=f"true-model backend: {', '.join(TRUE_BACKENDS)}")
    p.add_argument("--random-actions", default="uniform",
                   help=f"how the random level 0 acts: {' or '.join(RANDOM_ACTIONS)} (default uniform; a level "
                        "collected with the other is collected again; the learner's round 0 is always smooth)")
    p.add_argument("--action-noise", default="gaussian",
                   help=f"how the noisy MPC levels 1-3 perturb the planner's actions: {' or '.join(ACTION_NOISE)} "
                        "(default gaussian, white per control step)")
    g = p.add_argument_group("learner (--source learner)")
    g.add_argument("--learner-model", default="det", help="the rounds' ensemble: det or stoch (default det)")
    g.add_argument("--learner-updates", type=_positive_int, default=None,
                   help="gradient updates of each round's model (default 10000)")
    g.add_argument("--learner-particles", type=int, default=None,
                   help="planning particles of the rounds' agent (default: the paper's)")
    g.add_argument("--learner-noise", type=float, default=0.0,
                   help="std of Gaussian exploration noise on the rounds' actions, in half action ranges (default 0)")
    g.add_argument("--learner-net", type=_net, default=None, metavar="LAYERSxUNITS",
                   help="the rounds' hidden layers and units, e.g. 2x32 (default: the paper's network)")
    g.add_argument("--learner-backend", default=None,
                   help=f"the rounds' learned-model implementation: {', '.join(LEARNED_IMPLS)} "
                        "(default warp-graph on CUDA, torch on the CPU)")
    g.add_argument("--learner-precision", default=None,
                   help="the rounds' planning matmul precision: fp32, tf32, fp16 or bf16 (default fp32; training "
                        "stays fp32; tf32 and 16 bits use a GPU's tensor cores)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    learner_given = [f"--{k.replace('_', '-')}" for k in ("learner_updates", "learner_particles", "learner_net",
                                                          "learner_backend", "learner_precision") if getattr(args, k) is not None]
    learner_given += [f for f, v, d in (("--learner-model", args.learner_model, "det"),
                                        ("--learner-noise", args.learner_noise, 0.0)) if v != d]
    try:
        if args.source not in SOURCES:
            raise ValueError(f"--source {args.source!r} is not known; allowed: {', '.join(SOURCES)}")
        task = get_task(args.task)
        levels = parse_levels(args.levels)
        if args.episodes < len(levels) or args.episodes % len(levels):
            raise ValueError(f"--episodes {args.episodes} must be a positive multiple of the {len(levels)} levels")
        for name in ("max_steps", "envs"):
            v = getattr(args, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} {v} must be >= 1")
        if args.max_steps is not None and args.max_steps > task.episode_steps:
            raise ValueError(f"--max-steps {args.max_steps} is longer than {task.name}'s episode of "
                             f"{task.episode_steps} control steps")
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
        learner = None
        if args.source == "learner":
            from .learner import LEARNER_UPDATES, LearnerConfig
            train = {} if args.learner_net is None else dict(zip(("hidden_layers", "hidden_units"), args.learner_net))
            learner = LearnerConfig(model=args.learner_model, updates=args.learner_updates or LEARNER_UPDATES,
                                    particles=args.learner_particles, noise=args.learner_noise, train=train,
                                    backend=args.learner_backend, precision=args.learner_precision or "fp32")
            learner.train_config(task.name, args.seed)  # a network the trainer refuses fails here
        elif learner_given:
            raise ValueError(f"{', '.join(learner_given)} apply to --source learner, not --source {args.source}")
        mpc_given = [f for f, v, d in (("--random-actions", args.random_actions, "uniform"),
                                       ("--action-noise", args.action_noise, "gaussian")) if v != d]
        if args.source == "learner" and mpc_given:
            raise ValueError(f"{', '.join(mpc_given)} apply to --source mpc or mpc-starts, not --source learner "
                             "(the learner's round 0 always acts with smooth random actions)")
        if args.seed < 0:
            raise ValueError(f"--seed {args.seed} is not allowed; it must be >= 0")
        storage.check_out_folder(args.out)
        device = resolve_device(args.device)
        source_budget(args.source, args.episodes // len(levels), args.max_steps or task.episode_steps)
    except ValueError as e:
        p.error(str(e))
    from .train import TrainingDiverged
    try:
        summary = collect_dataset(task, args.out, levels=levels, episodes_per_level=args.episodes // len(levels),
                                  source=args.source, max_steps=args.max_steps, seed=args.seed, device=device,
                                  n_envs=args.envs, backend=args.backend, random_actions=args.random_actions,
                                  action_noise=args.action_noise, learner=learner, progress=not args.no_progress)
    except ValueError as e:
        p.error(str(e))
    except TrainingDiverged as e:
        print(f"warpmb.collect: a learner round's model diverged, the rounds before it are kept in {args.out}: {e}",
              file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
