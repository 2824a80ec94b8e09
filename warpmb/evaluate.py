"""Runs MPC episodes in the real simulator and writes ``summary.json`` and ``episode_<i>.npz``.

    python -m warpmb.evaluate --task walker-walk --model true --episodes 5 --out runs/walker

Episodes run in batches of ``--envs`` environments that the agent plans for in one call. Finished
batches are written atomically; running the same command again resumes after the last one.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import storage
from .agent import MPCAgent
from .backends import LEARNED_IMPLS, TRUE_BACKENDS, default_true_backend, make_learned_dynamics, make_true_dynamics
from .backends.learned import torch_matmul_precision
from .config import EXECUTE_MODES, PlannerConfig, default_elites, paper_planner
from .devices import device_name, resolve_device
from .episodes import run_episodes
from .eval_episodes import Episode, StoredEpisode, batches, clear_folder, episode_path, load_episode, old_identity
from .kernels.rollout import PRECISIONS
from .metrics import horizon_reward_discrepancy, reward_discrepancy
from .tasks import TASK_NAMES, Task, get_task


def episode_seed(seed: int, index: int) -> np.random.RandomState:
    """The reset distribution's random state of episode ``index`` of a run seeded with ``seed``."""
    return np.random.RandomState([seed, index])


def run_batch(task: Task, agent: MPCAgent, indices: list[int], seed: int, max_steps: int,
              progress: bool = True, prefix_agent: MPCAgent | None = None, prefix_steps: int = 0) -> list[Episode]:
    """Runs episodes ``indices`` side by side, the agent planning for all of them at once.

    Reward discrepancy: at every replan the planner predicts the reward after the chosen plan's first
    planned step (``plan_dt`` seconds ahead); it is compared with the reward observed ``plan_dt``
    later in the real environment (exactly the planned action when plan_dt == control_dt; interpolated
    in time otherwise, see ``reward_discrepancy``). The horizon reward discrepancy compares the plan's
    predicted mean reward over its whole horizon with the mean then obtained (the agent replans on the
    way): the planner exploiting the model shows there even where the first step is predicted well.

    With ``prefix_agent`` the first ``prefix_steps`` control steps are planned by it (the true model),
    then ``agent`` takes over from a fresh plan; the discrepancies count ``agent``'s plans only.
    """
    envs = [task.make_env(episode_seed(seed, i)) for i in indices]
    for e in envs:
        e.reset()
    agent.reset()
    if prefix_agent is not None:
        prefix_agent.reset()
    predicted: list[tuple[int, np.ndarray]] = []  # (control step of the plan, (B,) predicted reward)
    predicted_h: list[tuple[int, np.ndarray]] = []  # (control step of the plan, (B,) mean over its horizon)
    step = [0]

    def policy(es):
        if step[0] < prefix_steps:
            step[0] += 1
            return prefix_agent.act(es, task.control_dt)
        n = agent.n_plans
        a = agent.act(es, task.control_dt)
        if agent.n_plans > n:
            rewards = agent.last_plan.expected_rewards
            predicted.append((step[0], rewards[:, 0].cpu().numpy()))
            predicted_h.append((step[0], rewards.mean(1).cpu().numpy()))
        step[0] += 1
        return a

    tr = run_episodes(task, envs, policy, max_steps, progress=progress,
                      desc=f"{task.name} episodes {indices[0]}-{indices[-1]}")
    disc = reward_discrepancy(predicted, tr.rewards, agent.cfg.plan_dt, task.control_dt)
    span = agent.cfg.n_steps * agent.cfg.plan_dt
    disc_h = horizon_reward_discrepancy(predicted_h, tr.rewards, span, task.control_dt)
    from .coverage import LEGGED_DOMAINS, torso_height
    heights = (torso_height(task.domain, tr.obs[:, 1:], tr.qpos[:, 1:],
                            task.obs_slice("height") if task.domain == "walker" else None)
               if task.domain in LEGGED_DOMAINS else np.zeros((len(indices), 0)))
    return [Episode(i, tr.qpos[j, 0], tr.qvel[j, 0], tr.actions[j], tr.obs[j], tr.rewards[j], tr.dmc_rewards[j],
                    task.control_dt, disc[:, j], horizon_reward_discrepancy=disc_h[:, j],
                    torso_height=heights[j].astype(np.float32))
            for j, i in enumerate(indices)]


@dataclass(frozen=True)
class ModelChoice:
    """What the agent plans with: the true simulator, or a trained checkpoint."""

    backend: str
    """A true-model backend (TRUE_BACKENDS) or a learned-model implementation (LEARNED_IMPLS)."""
    checkpoint: Path | None = None
    """None plans with the true simulator."""
    data: Path | None = None
    """Dataset whose test split gives the checkpoint's multi-step MSE (default: the one it was trained on)."""

    @property
    def learned(self) -> bool:
        return self.checkpoint is not None


def _file_hash(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _learned_metrics(model, info: dict, task: Task, data: Path | None) -> dict:
    """The checkpoint's multi-step MSE on its dataset's test split (if the dataset can be found).

    The dataset is one of the task the checkpoint was trained for (``info["task"]``), which is
    ``task`` except when a model is transferred to another task of its domain.
    """
    from .data import Dataset
    from .metrics import multistep_mse_detail
    given = data is not None
    data = data or (Path(info["dataset"]["path"]) if isinstance(info.get("dataset"), dict)
                    and info["dataset"].get("path") else None)
    if data is None or (not given and not Path(data).exists()):
        print("warpmb: no dataset found for the multi-step MSE; pass --data DIR", file=sys.stderr)
        return dict(mse=None)
    try:
        ds = Dataset.load(data, task=info["task"])
    except (ValueError, OSError) as e:  # not made by this run, so not made again: the user's to mend
        raise ValueError(f"{'--data' if given else 'the dataset the checkpoint was trained on,'} {data}: "
                         f"{e}") from e
    try:
        r = multistep_mse_detail(model, ds.split("test"), ds.base_dt, 0.5, info["obs_var"])
        # The same on the model's own training episodes (every 4th start: the train split is 4x the
        # test split): close to ``mse`` means more updates may help, far below it means overfitting.
        trained = [lv for lv in (info.get("dataset") or {}).get("levels") or [] if lv in ds.levels]
        r_train = multistep_mse_detail(model, ds.split("train", trained or None), ds.base_dt, 0.5, info["obs_var"],
                                       stride=4)
    except ValueError as e:  # e.g. test episodes shorter than the 0.5 s horizon
        print(f"warpmb: no multi-step MSE: {e}", file=sys.stderr)
        return dict(mse=None, mse_error=str(e), mse_data=str(data))
    out = dict(mse=r.mse, mse_per_dim=[float(v) for v in r.per_dim], mse_nonfinite_rollouts=r.n_nonfinite,
               mse_train=r_train.mse, mse_data=str(data))
    out.update(_lying_mse(model, info, task, ds))
    return out


def _lying_mse(model, info: dict, task: Task, ds) -> dict:
    """For walker and humanoid, the multi-step MSE from the test split's start states with the torso below
    0.8 m (``lying_start_mask``) and their share of the starts."""
    from .coverage import lying_start_mask
    from .metrics import multistep_mse_detail
    lying = lying_start_mask(task)
    if lying is None:
        return {}
    test = ds.split("test")
    try:
        r = multistep_mse_detail(model, test, ds.base_dt, 0.5, info["obs_var"], start_mask=lying)
    except ValueError as e:  # no lying start in the test split
        return dict(mse_lying=None, mse_lying_error=str(e))
    return dict(mse_lying=r.mse, mse_lying_starts=r.n_starts)


def evaluate(task: Task, cfg: PlannerConfig, *, episodes: int, n_envs: int, seed: int, max_steps: int | None,
             device: torch.device, model: ModelChoice, out: Path, progress: bool = True,
             transfer: bool = False, precision: str = "fp32", gaussian_mean: bool = False,
             true_prefix: int = 0, true_backend: str | None = None, overwrite: bool = False) -> dict:
    """Runs (or resumes) the episodes and writes the summary; returns it.

    ``out`` records the run's identity (``identity.json``: the settings below, their hash, and ``n_envs``,
    which seeds the batches); a folder holding episodes of another identity raises
    storage.IdentityMismatch naming the fields, unless ``overwrite``, which removes them first. A damaged
    episode file is moved aside and its batch run again. ``wall_time_s`` is the total over the runs that
    made the episodes (``wall_time_runs_s``: each run's share).

    ``gaussian_mean=True`` plans with a Gaussian checkpoint's mean (``EnsembleMLP.mean_model``: no
    sampled noise in the rollouts); it is part of the settings.

    ``precision`` "tf32" plans with TF32 matmuls (a learned model: the Warp rollout's tile matmuls,
    torch's with ``allow_tf32``), "fp16"/"bf16" with mixed precision (16-bit matmul inputs, fp32
    accumulation, state and rewards; both backends); it is part of the settings.

    ``transfer=True`` lets a checkpoint trained on another task of the same domain (same observation
    and action layout, e.g. walker-walk for walker-run) plan on ``task``, with ``task``'s reward; the
    summary then names the training task in ``trained_task``.

    ``true_prefix=K`` plans the first K control steps of every episode with the true model
    (``true_backend``, the paper's planner with the same overrides) and hands over to the learned model:
    with the walker's fall and get-up played by the simulator, what remains is the learned model's
    walking. The summary lists every episode's fall and get-up steps for walker and humanoid either way.
    """
    max_steps = task.episode_steps if max_steps is None else max_steps
    if not 1 <= max_steps <= task.episode_steps:
        raise ValueError(f"--max-steps {max_steps} must be in [1, {task.episode_steps}] ({task.name}'s episode of "
                         f"{task.episode_steps} control steps)")
    if n_envs < 1 or episodes < 1:
        raise ValueError(f"episodes={episodes} and n_envs={n_envs} must be >= 1")
    if true_prefix < 0 or true_prefix > max_steps:
        raise ValueError(f"--true-prefix {true_prefix} must be in [0, {max_steps}] (the episode's control steps)")
    if true_prefix and not model.learned:
        raise ValueError(f"--true-prefix {true_prefix} hands over to a learned model (--model CKPT); the true "
                         "model plans the whole episode anyway")
    settings = dict(task=task.name, model="true" if not model.learned else str(model.checkpoint),
                    backend=model.backend, seed=seed, max_steps=max_steps, control_dt=task.control_dt,
                    planner=cfg.settings())
    if precision != "fp32":  # (fp32 runs keep the settings hash they had before the option existed)
        if not model.learned:
            raise ValueError(f"precision={precision!r} applies to learned models; the true model plans in fp32/fp64")
        settings["precision"] = precision
    if gaussian_mean and not model.learned:
        raise ValueError("gaussian_mean applies to a learned Gaussian model, not the true one")
    if gaussian_mean:  # (left out when off: earlier results keep their settings hashes)
        settings["gaussian_mean"] = True
    if true_prefix:  # (likewise)
        true_backend = true_backend or default_true_backend(device)
        settings.update(true_prefix=true_prefix, true_backend=true_backend)
    extra: dict = {}
    net = info = None
    if model.learned:
        from .checkpoints import load_checkpoint
        net, info = load_checkpoint(model.checkpoint, device)
        if info["task"] != task.name:
            src = get_task(info["task"])
            if not (transfer and (src.domain, src.obs_dim, src.act_dim) == (task.domain, task.obs_dim, task.act_dim)):
                raise ValueError(f"checkpoint {model.checkpoint} was trained for {info['task']!r}, not {task.name!r}"
                                 + (" (a model transfers only between tasks of one domain)" if transfer else ""))
            settings["trained_task"] = info["task"]
        settings["checkpoint_sha"] = _file_hash(model.checkpoint)
        if gaussian_mean:
            if not net.gaussian:
                raise ValueError(f"gaussian_mean applies to a Gaussian checkpoint; {model.checkpoint} is deterministic")
            net = net.mean_model()  # (the multi-step MSE rolls out the mean either way)
        extra = _learned_metrics(net, info, task, model.data)  # before the episodes: a bad --data fails early
    h = storage.settings_hash(settings)
    out.mkdir(parents=True, exist_ok=True)
    identity = dict(settings, envs=n_envs)
    old = old_identity(out, settings, h)
    if storage.check_identity(out, {"settings_hash": h} if old is not None and set(old) == {"settings_hash"}
                              else identity, old=old, what="episodes", overwrite=overwrite):
        clear_folder(out)
    storage.write_identity(out, identity)
    plan = batches(episodes, n_envs)
    stored = {i: st for b in plan for i in b if (st := load_episode(episode_path(out, i), h, b)) is not None}
    done = {i: st.episode for i, st in stored.items()}
    if done:
        print(f"warpmb: resuming: {len(done)} of {episodes} episodes already in {out}", file=sys.stderr)
    todo = [b for b in plan if any(i not in done for i in b)]
    dynamics = prefix = None
    if todo:
        dynamics = (make_learned_dynamics(net, task, model.backend, seed=seed, precision=precision) if model.learned
                    else make_true_dynamics(model.backend, task, cfg.plan_dt, device))
        if true_prefix:
            true_cfg = cfg.replace(plan_dt=paper_planner(task.domain).plan_dt, disagreement_penalty=0.0)
            prefix = (true_prefix, true_cfg, make_true_dynamics(true_backend, task, true_cfg.plan_dt, device))
    with torch_matmul_precision(precision):
        _run_batches(task, cfg, todo, done, stored, n_envs, seed, max_steps, device, model, dynamics, out, h, progress,
                     prefix)
    wall, wall_runs = _wall_times(stored.values())
    eps = [done[i] for i in range(episodes)]
    norm = np.array([e.normalized_reward for e in eps])
    disc = np.concatenate([e.reward_discrepancy for e in eps])
    disc_h = np.concatenate([e.horizon_reward_discrepancy for e in eps])
    summary = dict(
        settings, settings_hash=h, device=str(device), device_name=device_name(device), n_envs=n_envs,
        episodes=[dict(index=e.index, normalized_reward=e.normalized_reward, dmc_return=e.dmc_return,
                       steps=len(e.rewards), reward_discrepancy_mean=_mean_or_none(e.reward_discrepancy),
                       horizon_reward_discrepancy_mean=_mean_or_none(e.horizon_reward_discrepancy),
                       n_diverged=e.n_diverged, **_falls_and_getups(task, e)) for e in eps],
        normalized_reward_mean=float(norm.mean()), normalized_reward_p20=float(np.percentile(norm, 20)),
        normalized_reward_p80=float(np.percentile(norm, 80)),
        dmc_return_mean=float(np.mean([e.dmc_return for e in eps])),
        reward_discrepancy_mean=_mean_or_none(disc),
        reward_discrepancy_abs_mean=_mean_or_none(np.abs(disc)),
        horizon_reward_discrepancy_mean=_mean_or_none(disc_h),
        n_diverged=int(sum(e.n_diverged for e in eps)), true_prefix=true_prefix,
        wall_time_s=wall, wall_time_runs_s=wall_runs, versions=storage.versions(), date=time.strftime("%Y-%m-%d"), **extra)
    storage.write_json(out / "summary.json", summary)
    return summary


def _falls_and_getups(task: Task, ep: Episode) -> dict:
    """The control steps of an episode's falls and get-ups (warpmb.coverage.transitions), for walker and
    humanoid (episodes that record the torso height); nothing for the other domains."""
    from .coverage import transitions
    if ep.torso_height.size == 0:
        return {}
    ev = transitions(ep.torso_height, ep.control_dt)
    return dict(fall_steps=[e.step for e in ev if e.kind == "fall"], getup_steps=[e.step for e in ev if e.kind == "getup"])


def _mean_or_none(x: np.ndarray) -> float | None:
    """The mean of ``x``, None when it is empty (no plan that the episode outlasted)."""
    return float(x.mean()) if x.size else None


def _wall_times(stored) -> tuple[float, list[float]]:
    """(total, per run in the order the runs came) seconds of the batches that made the stored episodes;
    each batch counts once (files from before runs were recorded count as one earlier run)."""
    per_batch = {}
    for st in stored:
        key = (st.run_id, tuple(st.batch) if st.batch is not None else st.wall_s)
        per_batch.setdefault(key, st.wall_s)
    runs: dict[str | None, float] = {}
    for (run, _), dt in per_batch.items():
        runs[run] = runs.get(run, 0.0) + dt
    return float(sum(runs.values())), [float(v) for v in runs.values()]


def _run_batches(task: Task, cfg: PlannerConfig, todo: list[list[int]], done: dict, stored: dict, n_envs: int,
                 seed: int, max_steps: int, device: torch.device, model: ModelChoice, dynamics, out: Path, h: str,
                 progress: bool, prefix: tuple | None = None) -> None:
    """Runs the batches ``todo`` (see ``batches``), writing each finished episode (atomically, with its
    batch, the batch's seconds and this run's id) and adding it to ``done`` and ``stored``."""
    for idx in todo:
        if hasattr(dynamics, "reseed"):  # a stochastic model's noise: seeded per batch, as the planner is
            dynamics.reseed(seed + 7919 * idx[0])
        agent = MPCAgent(task, cfg, dynamics, len(idx), device, seed=seed * 100003 + idx[0],
                         warp_planner=model.backend == "warp-graph")
        prefix_agent = None
        if prefix is not None:  # (steps, planner config, true dynamics)
            prefix_agent = MPCAgent(task, prefix[1], prefix[2], len(idx), device, seed=seed * 100003 + idx[0])
        t0 = time.perf_counter()
        batch = run_batch(task, agent, idx, seed, max_steps, progress, prefix_agent, 0 if prefix is None else prefix[0])
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        dt = time.perf_counter() - t0
        for j, ep in enumerate(batch):
            ep.n_diverged = int(agent.n_diverged[j])
            storage.save_npz(episode_path(out, ep.index), settings_hash=h, index=ep.index, qpos0=ep.qpos0,
                             qvel0=ep.qvel0, actions=ep.actions, observations=ep.observations, rewards=ep.rewards,
                             dmc_rewards=ep.dmc_rewards, control_dt=ep.control_dt, wall_s=dt,
                             reward_discrepancy=ep.reward_discrepancy, n_diverged=ep.n_diverged,
                             horizon_reward_discrepancy=ep.horizon_reward_discrepancy,
                             torso_height=ep.torso_height, batch=np.array(idx), run_id=storage.RUN_ID,
                             n_envs=n_envs)
            done[ep.index] = ep
            stored[ep.index] = StoredEpisode(ep, h, list(idx), dt, storage.RUN_ID, n_envs)
        print(f"warpmb: episodes {idx}: normalized reward "
              f"{', '.join(f'{ep.normalized_reward:.1f}' for ep in batch)} ({dt:.1f} s)", file=sys.stderr)


def planner_from_args(task: Task, args: argparse.Namespace) -> PlannerConfig:
    """The paper's planner for the task with the command line's overrides."""
    changes = {k: v for k, v in dict(n_particles=args.particles, horizon=args.horizon, n_iterations=args.iterations,
                                     execute=args.execute, replan_interval=args.replan_interval,
                                     sigma=args.sigma, beta=args.beta,
                                     disagreement_penalty=args.disagreement_penalty).items() if v is not None}
    cfg = paper_planner(task.domain)
    if getattr(args, "elites", None) is not None:
        changes["n_elites"] = args.elites
    elif "n_particles" in changes:
        changes["n_elites"] = default_elites(changes["n_particles"], cfg.n_elites)
        if changes["n_elites"] != cfg.n_elites:
            print(f"warpmb: --particles {changes['n_particles']}: {changes['n_elites']} elites (the paper's "
                  f"{cfg.n_elites} with 10 particles each at most, at least 2, at most the particles; --elites "
                  "sets them)", file=sys.stderr)
    return cfg.replace(**changes)


def add_planner_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("planner overrides (defaults: the paper's MPC table for the task)")
    g.add_argument("--particles", type=int, help="action sequences per planning step")
    g.add_argument("--elites", type=int, help="elite sequences the CEM refits to (default: the paper's, or with "
                   "--particles N one per 10 of them, at least 2 and at most N)")
    g.add_argument("--horizon", type=float, help="planning horizon [s]")
    g.add_argument("--iterations", type=int, help="CEM iterations")
    g.add_argument("--execute", choices=EXECUTE_MODES, help="execute the best sample or the elite mean")
    g.add_argument("--replan-interval", type=float, help="seconds between replans")
    g.add_argument("--sigma", type=float, help="exploration noise std")
    g.add_argument("--beta", type=float, help="colored-noise exponent")
    g.add_argument("--disagreement-penalty", type=float, metavar="LAMBDA",
                   help="rank sequences by mean - LAMBDA * std of the ensemble members' returns (learned model; "
                        "default 0, the paper's mean)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", required=True, help=f"one of: {', '.join(TASK_NAMES)}")
    p.add_argument("--model", default="true", help="'true' plans with the simulator; a checkpoint path plans with "
                   "that learned model (python -m warpmb.train)")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--envs", type=int, default=None, help="episodes run side by side (default: all on CUDA, 1 on CPU)")
    p.add_argument("--max-steps", type=int, default=None, help="executed actions per episode (default: full episode)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: the GPU if present)")
    p.add_argument("--backend", default=None, help=f"true model: {', '.join(TRUE_BACKENDS)}; learned model: "
                   f"{', '.join(LEARNED_IMPLS)} (default: mujoco-warp / warp-graph on CUDA, mujoco-c / torch on the CPU)")
    p.add_argument("--data", type=Path, default=None, help="dataset for a checkpoint's multi-step MSE "
                   "(default: the one it was trained on)")
    p.add_argument("--precision", default="fp32", choices=PRECISIONS,
                   help="a learned model's matmul precision (default fp32); tf32: the Warp rollout's tile matmuls "
                        "and torch's take TF32 inputs; fp16, bf16: mixed precision (16-bit weights, inputs and "
                        "activations, fp32 accumulation, state and rewards)")
    p.add_argument("--gaussian-mean", action="store_true",
                   help="plan with a stochastic (Gaussian) checkpoint's mean, xi = 0: no sampled noise in the "
                        "planner's rollouts")
    p.add_argument("--true-prefix", type=int, default=0, metavar="K",
                   help="plan the first K control steps of each episode with the true model, then hand over to "
                        "the learned model (default 0: the learned model throughout)")
    p.add_argument("--true-backend", default=None,
                   help=f"the true model of --true-prefix: {', '.join(TRUE_BACKENDS)} (default: the device's best)")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--overwrite", action="store_true",
                   help="replace the episodes in --out of a run with other settings (default: refuse, exit 2)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--video", type=Path, default=None, metavar="FILE",
                   help="at the end, render the episodes side by side into FILE.mp4 or FILE.gif (python -m warpmb.render)")
    add_planner_args(p)
    args = p.parse_args(argv)
    try:
        task = get_task(args.task)
        ckpt = None if args.model == "true" else Path(args.model)
        if ckpt is not None and not ckpt.is_file():
            raise ValueError(f"--model {args.model!r} is neither 'true' nor a checkpoint file")
        for name in ("episodes", "envs", "max_steps", "elites"):
            v = getattr(args, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} {v} must be >= 1")
        if args.max_steps is not None and args.max_steps > task.episode_steps:
            raise ValueError(f"--max-steps {args.max_steps} is longer than {task.name}'s episode of "
                             f"{task.episode_steps} control steps; allowed: 1 to {task.episode_steps}")
        if args.elites is not None and args.elites > (args.particles or paper_planner(task.domain).n_particles):
            raise ValueError(f"--elites {args.elites} must be at most the particles "
                             f"({args.particles or paper_planner(task.domain).n_particles})")
        if args.seed < 0:
            raise ValueError(f"--seed {args.seed} must be >= 0")
        storage.check_out_folder(args.out)
        device = resolve_device(args.device)
        allowed = LEARNED_IMPLS if ckpt else TRUE_BACKENDS
        backend = args.backend or (("warp-graph" if device.type == "cuda" else "torch") if ckpt
                                   else default_true_backend(device))
        if backend not in allowed:
            raise ValueError(f"--backend {backend!r} is not known for this model; allowed: {', '.join(allowed)}")
        if backend == "torch-graph" and device.type != "cuda":
            raise ValueError("--backend torch-graph needs CUDA")
        if args.precision != "fp32" and not ckpt:
            raise ValueError(f"--precision {args.precision} applies to a learned model (--model CKPT), not the true one")
        cfg = planner_from_args(task, args)
        if args.gaussian_mean and not ckpt:
            raise ValueError("--gaussian-mean applies to a stochastic checkpoint (--model CKPT), not the true model")
        if cfg.disagreement_penalty > 0 and not ckpt:
            raise ValueError(f"--disagreement-penalty {cfg.disagreement_penalty} applies to a learned ensemble "
                             "(--model CKPT), not the true model")
        if ckpt:
            from .checkpoints import load_checkpoint
            net, info = load_checkpoint(ckpt, "cpu")
            if info["task"] != task.name:
                src = get_task(info["task"]) if info["task"] in TASK_NAMES else None
                same = src is not None and (src.domain, src.obs_dim, src.act_dim) == (task.domain, task.obs_dim,
                                                                                     task.act_dim)
                raise ValueError(f"--model {ckpt} was trained for {info['task']!r}, not --task {task.name}"
                                 + ("; a model of another task plans only through the ablation runner's "
                                    "transfer experiment" if same else ""))
            if args.gaussian_mean and not net.gaussian:
                raise ValueError(f"--gaussian-mean needs a stochastic (Gaussian) checkpoint; {ckpt} is deterministic")
            cfg = cfg.replace(plan_dt=float(info["dt"]))  # same CEM, the model's step
        n_envs = args.envs or (args.episodes if device.type == "cuda" else 1)
        steps = args.max_steps or task.episode_steps
        if args.true_prefix < 0 or args.true_prefix > steps:
            raise ValueError(f"--true-prefix {args.true_prefix} must be in [0, {steps}] (the episode's control steps)")
        if args.true_prefix and not ckpt:
            raise ValueError(f"--true-prefix {args.true_prefix} hands over to a learned model (--model CKPT)")
        if args.true_backend is not None and args.true_backend not in TRUE_BACKENDS:
            raise ValueError(f"--true-backend {args.true_backend!r} is not known; allowed: {', '.join(TRUE_BACKENDS)}")
        if args.video is not None:  # (before the episodes run: the file's format, imageio, a GL backend)
            from . import render
            render.check_ready(args.video)
    except ValueError as e:
        p.error(str(e))
    try:
        summary = evaluate(task, cfg, episodes=args.episodes, n_envs=n_envs, seed=args.seed,
                           max_steps=args.max_steps, device=device, model=ModelChoice(backend, ckpt, args.data),
                           out=args.out, progress=not args.no_progress, precision=args.precision,
                           gaussian_mean=args.gaussian_mean, true_prefix=args.true_prefix,
                           true_backend=args.true_backend, overwrite=args.overwrite)
    except ValueError as e:  # an input found bad once read (a dataset, the folder's episodes): exit code 2
        p.error(str(e))
    print(json.dumps({k: summary[k] for k in ("task", "normalized_reward_mean", "dmc_return_mean", "wall_time_s",
                                                "device_name")}, indent=1))
    if args.video is not None:
        return render.run([episode_path(args.out, i) for i in range(args.episodes)], args.video)
    return 0


if __name__ == "__main__":
    sys.exit(main())
