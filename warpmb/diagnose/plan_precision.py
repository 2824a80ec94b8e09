"""How much mixed precision changes what the planner picks: one checkpoint ranking the same sequences at fp32 and at 16 bits.

    python -m warpmb.diagnose plan_precision CHECKPOINT DATA_DIR [--states 64] [--precisions fp16 bf16]
        [--impl torch|warp] [--warm 3] [--levels 0 1 2 3 4] [--seed 0]

From ``--states`` observations of the dataset's test split (drawn evenly over ``--levels``, seeded),
plans ``--warm`` times at fp32 with the checkpoint (the paper's CEM for the task at the model's time
step, every member held fixed, as ``warpmb.evaluate`` does), then samples one set of the planner's
sequences around that plan and rolls the same sequences out at fp32 and at each of ``--precisions``
(mixed precision: 16-bit weights, inputs and activations, fp32 accumulation and state). The paper's
planner executes the first-ranked sequence (``execute: argmax``, one CEM iteration), so what decides
an action is the ranking's top. Per precision, over the states (median, and the 10th or 90th
percentile in brackets, unless said otherwise):

- return error: |16-bit - fp32| predicted return of a sequence, as a fraction of the std of the fp32
  returns over the samples (how far the ranking's scores move against how far apart they are);
- rank corr.: Spearman correlation of the 16-bit and fp32 returns over the samples;
- same first: the share of states where both rank the same sequence first;
- regret: the fp32 return of the fp32 first-ranked sequence minus that of the 16-bit one, in the same
  std units (0 where they agree), its mean and largest value over the states;
- state error: the RMS over dimensions of the 16-bit minus fp32 predicted last observation, in units
  of the dataset's observation std (the model's own error is its multi-step MSE, in the same units
  squared).

``--impl warp`` runs the fused Warp rollout (Warp's CPU device without a GPU) instead of torch.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import prog
from .plan_disagreement import _corr

LOW_PRECISIONS = ("fp16", "bf16")


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman correlation of two (P,) arrays: plan_disagreement's correlation of their ranks (ranks by
    argsort; ties are rare in float returns)."""
    return _corr(np.argsort(np.argsort(a)), np.argsort(np.argsort(b)))


def draw_states(dataset, n: int, levels: list[int], seed: int) -> np.ndarray:
    """(n, obs_dim) observations of the test split, as evenly over ``levels`` as n allows, seeded;
    ValueError for a level without test episodes (a level of one episode)."""
    rng = np.random.default_rng(seed)
    per = [n // len(levels) + (i < n % len(levels)) for i in range(len(levels))]
    out = []
    for lv, k in zip(levels, per):
        obs = dataset.split("test", [lv]).obs  # (N, K+1, D)
        flat = obs.reshape(-1, obs.shape[-1])
        if k and not len(flat):
            raise ValueError(f"level {lv} has no test episodes (it holds {dataset.levels[lv].n_episodes}); "
                             "pass --levels without it")
        out.append(flat[rng.choice(len(flat), size=k, replace=len(flat) < k)])
    return np.concatenate(out).astype(np.float32)


def compare_precisions(model, task, cfg, obs: np.ndarray, precisions: list[str], *, impl: str = "torch",
                       warm: int = 3, seed: int = 0, obs_std: np.ndarray | None = None) -> dict[str, dict]:
    """The planner's samples at ``obs`` ranked at fp32 and at each of ``precisions``.

    Args:
      model: a trained ensemble; task: its Task; cfg: its PlannerConfig.
      obs: (B, obs_dim) start observations; precisions: e.g. ["fp16", "bf16"].
      impl: "torch" or "warp" (make_learned_dynamics); obs_std: (obs_dim,) scale of the state error
        (default 1).
    Returns:
      {precision: {"return_err", "rank_corr", "same_first", "regret", "state_err"}}, each a (B,) numpy
      array over the states (see the module's docstring; return_err is the mean over the samples).
    """
    import torch

    from ..backends import make_learned_dynamics
    from ..backends.protocol import StartStates
    from ..planner import CEMPlanner

    if warm < 1:
        raise ValueError(f"warm={warm} must be >= 1")
    b = obs.shape[0]
    start = StartStates(torch.as_tensor(obs, dtype=torch.float32), None, None)
    fp32 = make_learned_dynamics(model, task, impl, seed=seed)
    planner = CEMPlanner(cfg, *task.action_bounds, b, seed=seed)
    for _ in range(warm):
        planner.plan(fp32, start)
    actions = planner.to_actions(planner.sample(planner.mean, torch.full_like(planner.mean, cfg.sigma)))

    def roll(dyn):
        r = dyn.rollout(start, actions, need_obs=True)
        return r.rewards.sum(-1).double().numpy(), r.obs[:, :, -1].double().numpy()  # (B, P), (B, P, D)

    ref_ret, ref_last = roll(fp32)
    scale = np.ones(obs.shape[1]) if obs_std is None else np.asarray(obs_std, dtype=np.float64)
    spread = ref_ret.std(1)  # (B,)
    spread = np.where(spread > 0, spread, np.nan)
    ref_first = ref_ret.argmax(1)
    rows = np.arange(b)
    out = {}
    for p in precisions:
        ret, last = roll(make_learned_dynamics(model, task, impl, seed=seed, precision=p))
        first = ret.argmax(1)
        out[p] = dict(
            return_err=np.abs(ret - ref_ret).mean(1) / spread,
            rank_corr=np.array([_spearman(ret[i], ref_ret[i]) for i in range(b)]),
            same_first=(first == ref_first).astype(np.float64),
            regret=(ref_ret[rows, ref_first] - ref_ret[rows, first]) / spread,
            state_err=np.sqrt((((last - ref_last) / scale) ** 2).mean(-1)).mean(1))
    return out


def summary_table(results: dict[str, dict]) -> str:
    """Markdown: one row per precision, medians over the states with the 10th (rank corr.) or 90th
    percentile (the errors) in brackets, the share of states with the same first-ranked sequence and
    the regret's mean (largest)."""
    lines = ["| precision | return error [std] | rank corr. | same first | regret [std], mean (max) | "
             "state error [obs std] |",
             "|---|---:|---:|---:|---:|---:|"]

    def q(x, hi=True):
        x = x[np.isfinite(x)]
        return f"{np.median(x):.3g} ({np.percentile(x, 90 if hi else 10):.3g})" if x.size else "-"

    def mean_max(x):
        x = x[np.isfinite(x)]
        return f"{x.mean():.3g} ({x.max():.3g})" if x.size else "-"
    for p, r in results.items():
        lines.append(f"| {p} | {q(r['return_err'])} | {q(r['rank_corr'], hi=False)} | "
                     f"{100 * r['same_first'].mean():.0f}% | {mean_max(r['regret'])} | {q(r['state_err'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=prog("plan_precision"), description=__doc__.splitlines()[0])
    p.add_argument("checkpoint", type=Path)
    p.add_argument("data", type=Path, help="the checkpoint's dataset folder (python -m warpmb.collect --out)")
    p.add_argument("--states", type=int, default=64, help="start states from the test split (default 64)")
    p.add_argument("--precisions", nargs="+", default=list(LOW_PRECISIONS),
                   help="precisions compared with fp32 (default: fp16 bf16)")
    p.add_argument("--impl", default="torch", help="torch (default) or warp: the fused Warp rollout")
    p.add_argument("--warm", type=int, default=3, help="fp32 planning steps at each state before sampling (default 3)")
    p.add_argument("--levels", type=int, nargs="+", default=None, help="dataset levels to draw from (default all)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    bad = [x for x in args.precisions if x not in LOW_PRECISIONS]
    if bad:
        p.error(f"--precisions {' '.join(bad)} not allowed; allowed: {', '.join(LOW_PRECISIONS)} (each is "
                "compared with fp32; TF32 is a GPU matmul mode)")
    if args.impl not in ("torch", "warp"):
        p.error(f"--impl {args.impl!r} is not known; allowed: torch, warp")
    if args.states < 1:
        p.error(f"--states {args.states} must be >= 1")
    if args.warm < 1:
        p.error(f"--warm {args.warm} must be >= 1")

    from ..config import paper_planner
    from ..data import Dataset
    from ..storage import read_input
    from ..tasks import get_task
    from ..train import load_checkpoint

    try:
        model, info = read_input(args.checkpoint, lambda c: load_checkpoint(c, "cpu"), "checkpoint")
        dataset = Dataset.load(args.data, info["task"])
    except ValueError as e:
        p.error(str(e))
    levels = sorted(dataset.levels) if args.levels is None else args.levels
    missing = [lv for lv in levels if lv not in dataset.levels]
    if missing:
        p.error(f"--levels {missing} not in {args.data}; it has levels {sorted(dataset.levels)}")
    task = get_task(info["task"])
    cfg = paper_planner(task.domain).replace(plan_dt=float(info["dt"]))
    try:
        obs = draw_states(dataset, args.states, levels, args.seed)
    except ValueError as e:
        p.error(str(e))
    obs_std = dataset.split("train").obs.reshape(-1, obs.shape[1]).std(0)
    results = compare_precisions(model, task, cfg, obs, args.precisions, impl=args.impl, warm=args.warm,
                                 seed=args.seed, obs_std=np.where(obs_std > 0, obs_std, 1.0))
    print(f"{info['task']}: {args.checkpoint.name}, {args.states} states from levels "
          f"{', '.join(map(str, levels))}, {cfg.n_particles} sampled sequences each, {args.impl} rollout")
    print(summary_table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
