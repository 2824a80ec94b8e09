"""Figures and tables of ablation stores: ``python -m warpmb.report DIR [DIR ...] [--out DIR/report]``.

For every experiment (and scale) in ``DIR/records`` (warpmb.results), as the paper draws them:

- ``curves``: normalized reward against gradient updates, one line per setting, the mean over seeds
  and evaluation episodes with the 20/80 percentile band; the true model as a horizontal band; below,
  the 0.5 s multi-step MSE against updates (mean over seeds, 20/80 percentile band of the seeds).
- ``sweep``: the final models' normalized reward against the setting's value, one line per model type.
- ``hist``: histograms of the reward discrepancy (predicted minus observed reward) of the final models.
- ``table``: the walker-transfer table (20th percentile / mean / 80th percentile) in markdown.

``index.md`` links every figure and table and lists the final rewards of every experiment, and the
final models' multi-step MSE by observation field (records that have ``mse_per_dim``). Where the store
holds the final models' evaluation episodes, it links a short clip per (setting, task) (``clips/``:
warpmb.render, when a GL backend works; ``--no-clips`` leaves them out).

Several stores (e.g. a GPU run's and the CPU runs beside it) are reported as one, the first ones
shadowing the later: a job (experiment, job id) found in more than one store is taken whole from the
first that has any record of it, and ``index.md`` says how many records of each store were shadowed
(and how many of those had other settings, a different ``job_hash``), and names the settings, tasks
and seeds found under different job ids in different stores (pooled like separate seeds).

A published study's folder (``results/<study>``, its records in ``records.jsonl``) is read like a
store. ``--export DIR`` writes the stores' records into such a folder; ``--published RESULTS DOCS``
draws every published figure into ``RESULTS/<study>/`` and rewrites the tables and figures of
``DOCS/results.md`` (warpmb.published).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import storage
from .experiments import EXPERIMENTS
from .results import is_records_folder, read_records

_MODEL_ORDER = {"true": 0, "det": 1, "stoch": 2}
REWARD_YLIM = (0.0, 1030.0)
"""Every reward axis spans the normalized reward's range [0, 1000] (an all-zero line is then read as
none of 1000, and panels compare at a glance, as in the paper's figures)."""


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> None:
    """Writes ``fig`` as a PNG of 256 colours (a third of the bytes of matplotlib's RGBA; the figures
    are line art)."""
    import io

    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    image = Image.open(buf).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    storage.atomic_write(path, lambda f: image.save(f, format="png", optimize=True))


def _stats(values: list[float]) -> tuple[float, float, float]:
    """(mean, 20th, 80th percentile) of the finite values (NaN when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return (np.nan,) * 3
    return float(v.mean()), float(np.percentile(v, 20)), float(np.percentile(v, 80))


def _setting_order(experiment: str, records: list[dict]) -> list[str]:
    """Setting labels in the experiment's order (unknown ones after, sorted)."""
    labels = {r["setting"] for r in records}
    exp = EXPERIMENTS.get(experiment)
    order: list[str] = []
    if exp is not None:
        tasks = tuple(dict.fromkeys(r["task"] for r in records))
        order = [s.label for s, _ in exp.grid(tasks) if s.label in labels]
    return list(dict.fromkeys(order + sorted(labels)))


def _tasks(records: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["task"] for r in sorted(records, key=lambda r: r["task"])))


def _final(records: list[dict]) -> list[dict]:
    return [r for r in records if r.get("final") and r.get("status") == "ok"]


def _axes(plt, n_rows: int, n_cols: int):
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(max(6.0, 4.2 * n_cols), 3.3 * n_rows), squeeze=False)
    return fig, axes


def provenance(records: list[dict]) -> str:
    """'NVIDIA H200, 2026-12-13': the devices and the dates (UTC) the records were made on."""
    devices = ", ".join(sorted({r.get("device_name", "?") for r in records})) or "?"
    dates = sorted({r["date"] for r in records if r.get("date")})
    when = "date not recorded" if not dates else dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}"
    return f"{devices}, {when}"


def _title(fig, text: str, records: list[dict]) -> None:
    fig.suptitle(f"{text}\n{provenance(records)}", fontsize=10)
    fig.tight_layout()


def plot_curves(experiment: str, records: list[dict], path: Path) -> None:
    """Reward (top row) and multi-step MSE (bottom row) against updates, one column per task."""
    plt = _plt()
    tasks, labels = _tasks(records), _setting_order(experiment, records)
    fig, axes = _axes(plt, 2, len(tasks))
    colors = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(labels)}
    for col, task in enumerate(tasks):
        ax_r, ax_m = axes[0, col], axes[1, col]
        rec_t = [r for r in records if r["task"] == task and r.get("status") == "ok"]
        max_u = max([r["updates"] for r in rec_t if r["updates"] is not None] or [1])
        for lab in labels:
            rs = [r for r in rec_t if r["setting"] == lab]
            if not rs:
                continue
            c = "black" if rs[0]["model"] == "true" else colors[lab]
            if rs[0]["model"] == "true":
                m, lo, hi = _stats([x for r in rs for x in r["episode_rewards"]])
                ax_r.axhline(m, color=c, ls="--", label=lab)
                ax_r.axhspan(lo, hi, color=c, alpha=0.1)
                continue
            by_u = defaultdict(list)
            for r in rs:
                by_u[r["updates"]].append(r)
            us = sorted(by_u)
            rew = np.array([_stats([x for r in by_u[u] for x in r["episode_rewards"]]) for u in us])
            mse = np.array([_stats([r.get("mse") for r in by_u[u]]) for u in us])
            ls = "--" if rs[0]["model"] == "stoch" else "-"
            ax_r.plot(us, rew[:, 0], marker="o", ms=3, color=c, ls=ls, label=lab)
            ax_r.fill_between(us, rew[:, 1], rew[:, 2], color=c, alpha=0.2)
            if np.isfinite(mse[:, 0]).any():
                ax_m.plot(us, mse[:, 0], marker="o", ms=3, color=c, ls=ls, label=lab)
                ax_m.fill_between(us, mse[:, 1], mse[:, 2], color=c, alpha=0.2)
        ax_r.set_title(task)
        ax_r.set_xlim(0, max_u * 1.02)
        ax_m.set_xlim(0, max_u * 1.02)
        ax_r.set_ylabel("normalized reward")
        ax_r.set_ylim(*REWARD_YLIM)
        ax_m.set_ylabel("multi-step MSE (0.5 s)")
        ax_m.set_xlabel("updates")
        ys = np.concatenate([ln.get_ydata() for ln in ax_m.lines] or [np.zeros(0)])
        ys = ys[np.isfinite(ys)]
        if ys.size and ys.min() > 0 and ys.max() / ys.min() > 10:
            ax_m.set_yscale("log")
    axes[0, -1].legend(fontsize=7, loc="best")
    _title(fig, f"{experiment}: learning curves (mean, 20/80 percentile band)", records)
    _save(fig, path)


def plot_sweep(experiment: str, records: list[dict], path: Path) -> None:
    """Final reward against the setting's x value, one line per model type, one panel per task."""
    plt = _plt()
    final = _final(records)
    tasks = _tasks(final)
    fig, axes = _axes(plt, 1, max(1, len(tasks)))
    exp = EXPERIMENTS.get(experiment)
    for col, task in enumerate(tasks):
        ax = axes[0, col]
        rec_t = [r for r in final if r["task"] == task]
        # a model without x values beside a sweep (the true model of disagreement-penalty): a reference line
        models = {r["model"] for r in rec_t}
        ref_models = models - {r["model"] for r in rec_t if r["x"] is not None}
        if len(ref_models) < len(models):
            for model in sorted(ref_models, key=lambda m: _MODEL_ORDER.get(m, 9)):
                mean, lo, hi = _stats([v for r in rec_t if r["model"] == model for v in r["episode_rewards"]])
                color = "black" if model == "true" else "gray"
                ax.axhline(mean, color=color, ls="--", label=model)
                ax.axhspan(lo, hi, color=color, alpha=0.08)
            rec_t = [r for r in rec_t if r["model"] not in ref_models]
        xs_all = list(dict.fromkeys(r["x"] if r["x"] is not None else r["setting"] for r in
                                    sorted(rec_t, key=lambda r: (_sortable(r["x"]), r["setting"]))))
        numeric = all(isinstance(x, (int, float)) for x in xs_all)
        pos = (lambda x: x) if numeric else (lambda x: xs_all.index(x))  # noqa: E731
        for model in sorted({r["model"] for r in rec_t}, key=lambda m: _MODEL_ORDER.get(m, 9)):
            by_x = defaultdict(list)
            for r in rec_t:
                if r["model"] == model:
                    by_x[r["x"] if r["x"] is not None else r["setting"]].extend(r["episode_rewards"])
            xs = [x for x in xs_all if x in by_x]
            st = np.array([_stats(by_x[x]) for x in xs])
            p = [pos(x) for x in xs]
            color = "black" if model == "true" else None
            ax.plot(p, st[:, 0], marker="o", label=model, color=color)
            ax.fill_between(p, st[:, 1], st[:, 2], alpha=0.2, color=color)
        ds = next((r.get("dataset_returns") for r in rec_t if r.get("dataset_returns")), None)
        if experiment == "dataset-level" and ds:
            lv = [x for x in xs_all if str(x) in ds]
            ax.plot(lv, [ds[str(x)]["mean"] for x in lv], ls=":", color="gray", label="dataset mean")
            ax.plot(lv, [ds[str(x)]["max"] for x in lv], ls="--", color="gray", label="dataset max")
        if numeric and len(xs_all) > 1 and min(xs_all) > 0 and max(xs_all) / min(xs_all) >= 20:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(xs_all)), [str(x) for x in xs_all], rotation=30, fontsize=7)
        ax.set_title(task)
        ax.set_xlabel(exp.x_label if exp else "setting")
        ax.set_ylabel("normalized reward (final model)")
        ax.set_ylim(*REWARD_YLIM)
    if tasks:
        axes[0, -1].legend(fontsize=7)
    _title(fig, f"{experiment}: final reward (mean, 20/80 percentile band)", records)
    _save(fig, path)


def plot_bars(experiment: str, records: list[dict], path: Path) -> None:
    """The final models' reward, one bar per setting (mean over seeds and episodes, 20/80 percentile
    whiskers, each seed's mean a dot), the true model as a dashed line; one panel per task."""
    plt = _plt()
    final = _final(records)
    tasks, labels = _tasks(final), _setting_order(experiment, final)
    fig, axes = _axes(plt, 1, max(1, len(tasks)))
    for col, task in enumerate(tasks):
        ax = axes[0, col]
        rec_t = [r for r in final if r["task"] == task]
        bars = [lab for lab in labels if any(r["setting"] == lab and r["model"] != "true" for r in rec_t)]
        for lab in labels:
            rs = [r for r in rec_t if r["setting"] == lab]
            if rs and lab not in bars:
                m, lo, hi = _stats([x for r in rs for x in r["episode_rewards"]])
                ax.axhline(m, color="black", ls="--", label=lab)
                ax.axhspan(lo, hi, color="black", alpha=0.08)
        for i, lab in enumerate(bars):
            rs = [r for r in rec_t if r["setting"] == lab]
            m, lo, hi = _stats([x for r in rs for x in r["episode_rewards"]])
            ax.bar(i, m, color=plt.cm.tab10(i % 10), alpha=0.8)
            ax.errorbar(i, m, yerr=[[max(0.0, m - lo)], [max(0.0, hi - m)]], color="black", capsize=4, lw=1)
            seeds = defaultdict(list)
            for r in rs:
                seeds[r["seed"]].extend(r["episode_rewards"])
            ax.plot([i] * len(seeds), [np.mean(v) for v in seeds.values()], "o", color="black", ms=3)
        long = max(map(len, bars or [""])) > 8
        ax.set_xticks(range(len(bars)), bars, rotation=20 if long else 0, ha="right" if long else "center", fontsize=8)
        ax.set_title(task)
        ax.set_ylabel("normalized reward (final model)")
        ax.set_ylim(*REWARD_YLIM)
        if any(not ln.get_label().startswith("_") for ln in ax.get_lines()):
            ax.legend(fontsize=7, loc="center right")
    _title(fig, f"{experiment}: final reward (mean, 20/80 percentile whiskers, seeds as dots)", records)
    _save(fig, path)


def _sortable(x):
    return (0, x, "") if isinstance(x, (int, float)) else (1, 0, str(x))


def plot_hist(experiment: str, records: list[dict], path: Path) -> None:
    """Reward-discrepancy histograms of the final models (density), one panel per task."""
    plt = _plt()
    final = _final(records)
    tasks, labels = _tasks(final), _setting_order(experiment, final)
    fig, axes = _axes(plt, 1, max(1, len(tasks)))
    colors = {lab: plt.cm.tab10(i % 10) for i, lab in enumerate(labels)}
    for col, task in enumerate(tasks):
        ax = axes[0, col]
        for lab in labels:
            rs = [r for r in final if r["task"] == task and r["setting"] == lab]
            if not rs:
                continue
            edges = np.asarray(rs[0]["reward_discrepancy_hist"]["edges"])
            counts = np.sum([r["reward_discrepancy_hist"]["counts"] for r in rs], axis=0)
            if counts.sum() == 0:
                continue
            dens = counts / counts.sum() / np.diff(edges)
            ax.stairs(dens, edges, label=lab, color="black" if rs[0]["model"] == "true" else colors[lab])
        ax.axvline(0, color="gray", lw=0.5)
        ax.set_title(task)
        ax.set_xlabel("reward discrepancy (predicted - observed)")
        ax.set_ylabel("density")
    if tasks:
        axes[0, -1].legend(fontsize=7)
    _title(fig, f"{experiment}: positive = the planner is too optimistic", records)
    _save(fig, path)


def transfer_table(records: list[dict]) -> str:
    """The walker-transfer table: rows = training task and model type (and the true model), columns =
    the task planned on, each 20th percentile / mean / 80th percentile over seeds and episodes."""
    final = _final(records)
    tasks = [t for t in ("walker-stand", "walker-walk", "walker-run") if any(r["task"] == t for r in final)]
    tasks += [t for t in _tasks(final) if t not in tasks]
    head = "| train task | model | " + " | ".join(f"{t}: p20 / mean / p80" for t in tasks) + " |"
    lines = [head, "|" + "---|" * (2 + len(tasks))]
    rows = sorted({(r["train_task"] if r["model"] != "true" else "-", r["model"]) for r in final},
                  key=lambda k: (k[0] == "-", tasks.index(k[0]) if k[0] in tasks else 0, _MODEL_ORDER.get(k[1], 9)))
    for src, model in rows:
        cells = []
        for t in tasks:
            rs = [r for r in final if r["task"] == t and r["model"] == model
                  and (model == "true" or r["train_task"] == src)]
            m, lo, hi = _stats([x for r in rs for x in r["episode_rewards"]])
            cell = "-" if not rs else f"{lo:.1f} / {m:.1f} / {hi:.1f}"
            cells.append(f"**{cell}**" if src == t and rs else cell)
        name = {"det": "deterministic ensemble", "stoch": "stochastic ensemble", "true": "true model"}.get(model, model)
        lines.append(f"| {src} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def final_table(experiment: str, records: list[dict]) -> str:
    """Final normalized reward mean (p20 / p80) and MSE per setting (rows) and task (columns)."""
    final = _final(records)
    tasks, labels = _tasks(final), _setting_order(experiment, final)
    lines = ["| setting | " + " | ".join(tasks) + " |", "|" + "---|" * (1 + len(tasks))]
    for lab in labels:
        cells = []
        for t in tasks:
            rs = [r for r in final if r["task"] == t and r["setting"] == lab]
            if not rs:
                cells.append("-")
                continue
            m, lo, hi = _stats([x for r in rs for x in r["episode_rewards"]])
            mse = _stats([r.get("mse") for r in rs])[0]
            cells.append(f"{m:.1f} ({lo:.1f} / {hi:.1f})" + (f", MSE {mse:.3g}" if np.isfinite(mse) else "")
                         + f", {len(rs)} seed{'s' * (len(rs) != 1)}")
        lines.append(f"| {lab} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def mse_field_table(experiment: str, records: list[dict]) -> str:
    """The final models' multi-step MSE split by observation field (mean over the field's dimensions
    and the seeds), one row per (task, setting); "" when no record has ``mse_per_dim`` (older ones)."""
    from .tasks import get_task
    final = [r for r in _final(records) if r.get("mse_per_dim")]
    rows = []
    for t in _tasks(final):
        task = get_task(t)
        for lab in _setting_order(experiment, final):
            rs = [r for r in final if r["task"] == t and r["setting"] == lab]
            if not rs:
                continue
            dims = np.asarray([r["mse_per_dim"] for r in rs], dtype=np.float64).mean(0)  # (D,)
            if len(dims) != task.obs_dim:
                continue
            parts = [f"{name} ({n}) {dims[task.obs_slice(name)].mean():.3g}" for name, n in task.obs_fields]
            rows.append(f"| {t} | {lab} | {dims.mean():.3g} | " + ", ".join(parts) + f" | {len(rs)} |")
    if not rows:
        return ""
    return "\n".join(["| task | setting | MSE | by field (dims) | seeds with it |", "|---|---|---:|---|---:|"] + rows) + "\n"


def plot_sources(experiment: str, records: list[dict], path: Path) -> None:
    """The data-source ablation: per task (columns) the final models' reward (top) and 0.5 s multi-step test
    MSE (bottom) per data source, det and stoch side by side (mean over seeds, each seed a dot); for walker
    and humanoid the MSE from lying start states (torso below 0.8 m) hatched beside it. The true model's
    reward is the dashed line. Each source's MSE is on its own test split."""
    plt = _plt()
    final = _final(records)
    tasks = _tasks(final)
    fig, axes = _axes(plt, 2, max(1, len(tasks)))
    for col, task in enumerate(tasks):
        rec_t = [r for r in final if r["task"] == task]
        sources = list(dict.fromkeys(r.get("data_source", "mpc") for r in rec_t if r["model"] != "true"))
        models = [m for m in ("det", "stoch") if any(r["model"] == m for r in rec_t)]
        width = 0.8 / max(1, len(models))
        top, bottom = axes[0, col], axes[1, col]
        for r in (r for r in rec_t if r["model"] == "true"):
            top.axhline(np.mean(r["episode_rewards"]), color="black", ls="--", lw=1,
                        label="true" if r is rec_t[0] or col == 0 else None)
        for j, model in enumerate(models):
            for i, src in enumerate(sources):
                rs = [r for r in rec_t if r["model"] == model and r.get("data_source", "mpc") == src]
                if not rs:
                    continue
                x = i + (j - (len(models) - 1) / 2) * width
                color = plt.cm.tab10(j)
                rew = [np.mean(r["episode_rewards"]) for r in rs]
                top.bar(x, np.mean(rew), width, color=color, alpha=0.8, label=model if i == 0 else None)
                top.plot([x] * len(rew), rew, "o", color="black", ms=3)
                mse = [r["mse"] for r in rs if r.get("mse") is not None]
                lying = [r["mse_lying"] for r in rs if r.get("mse_lying") is not None]
                if mse:
                    bottom.bar(x - width / 4 if lying else x, np.mean(mse), width / 2 if lying else width, color=color,
                               alpha=0.8, label=model if i == 0 else None)
                if lying:
                    bottom.bar(x + width / 4, np.mean(lying), width / 2, color=color, alpha=0.4, hatch="//",
                               label=f"{model}, lying starts" if i == 0 else None)
        for ax in (top, bottom):
            ax.set_xticks(range(len(sources)), sources, fontsize=8)
        top.set_title(task)
        top.set_ylabel("normalized reward (final model)")
        top.set_ylim(*REWARD_YLIM)
        bottom.set_ylabel("0.5 s multi-step test MSE")
        bottom.set_xlabel("data source")
        heights = [b.get_height() for b in bottom.patches]
        if heights and min(heights) > 0 and max(heights) / min(heights) > 10:  # decades apart: log scale
            bottom.set_yscale("log")
    if tasks:
        axes[0, -1].legend(fontsize=7)
        axes[1, -1].legend(fontsize=7)
    _title(fig, f"{experiment}: reward and test MSE per data source (equal transitions)", records)
    _save(fig, path)


def plot_coverage(rows: list[dict], path: Path) -> None:
    """What each dataset level covers (rows of kind "level", warpmb.published.level_row, with their
    ``coverage``): per dataset (columns) the levels' normalized return min / mean / max (top) and, below,
    the share of steps lying (walker, humanoid; the get-ups written over each bar) or touching the spinner
    (finger)."""
    plt = _plt()
    groups: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        groups[r.get("dataset") or r["task"]].append(r)
    fig, axes = _axes(plt, 2, max(1, len(groups)))
    for col, (name, rs) in enumerate(groups.items()):
        rs = sorted(rs, key=lambda r: r["level"])
        lv = [r["level"] for r in rs]
        cov = [r.get("coverage") or {} for r in rs]
        mean = np.array([r["return_mean"] for r in rs])
        err = [mean - [r["return_min"] for r in rs], np.array([r["return_max"] for r in rs]) - mean]
        top, bottom = axes[0, col], axes[1, col]
        top.errorbar(lv, mean, yerr=err, marker="o", capsize=4)
        top.set_title(name, fontsize=9)
        top.set_ylabel("normalized return (min / mean / max)")
        top.set_ylim(*REWARD_YLIM)
        if any("lying_share" in c for c in cov):
            share = [100 * c.get("lying_share", np.nan) for c in cov]
            bottom.bar(lv, share, color="tab:brown", alpha=0.8)
            for x, y, c in zip(lv, share, cov):
                bottom.annotate(f"{c.get('getups', 0)} up", (x, y), ha="center", va="bottom", fontsize=7)
            bottom.set_ylabel("steps with the torso below 0.8 m [%]")
        elif any("contact_share" in c for c in cov):
            bottom.bar(lv, [100 * c.get("contact_share", np.nan) for c in cov], color="tab:green", alpha=0.8)
            bottom.set_ylabel("steps touching the spinner [%]")
        else:
            bottom.set_visible(False)
        bottom.set_ylim(0, 105)
        for ax in (top, bottom):
            ax.set_xticks(lv)
        bottom.set_xlabel("level")
    _title(fig, "dataset levels: return spread and coverage", rows)
    _save(fig, path)


CLIP = dict(steps=200, width=160, height=120, fps=25.0)
"""A report's clip: the first 200 control steps of episode 0, small (options of python -m warpmb.render)."""


def _episodes_dir(rec: dict, roots: Sequence[Path]) -> Path | None:
    """Where a record's evaluation episodes lie: its ``eval_dir``, or the same ``evals/...`` path under one of
    the stores (a store moved or reported from elsewhere); None where episode 0 is not stored."""
    if not rec.get("eval_dir"):
        return None
    d = Path(rec["eval_dir"])
    tried = [d] + ([Path(root, *d.parts[d.parts.index("evals"):]) for root in roots] if "evals" in d.parts else [])
    return next((c for c in tried if (c / "episode_0.npz").is_file() and (c / "summary.json").is_file()), None)


def clips(by_experiment: dict[str, list[dict]], roots: Sequence[Path], out: Path) -> tuple[dict, str | None]:
    """Renders a clip (CLIP) per (experiment, scale, task, setting) whose final model's episodes the stores
    hold (the lowest seed's episode 0) into ``out/clips/``, all in one python -m warpmb.render process;
    a clip newer than its episode is kept. Returns index.md's lines per (experiment, scale), and a
    one-line notice when no clip could be drawn (no GL backend, no imageio)."""
    from . import render
    wanted: dict[tuple[str, str], list[tuple[str, str, dict]]] = defaultdict(list)
    for name, recs in by_experiment.items():
        for scale in sorted({r["scale"] for r in recs}):
            rs = _final([r for r in recs if r["scale"] == scale])
            for task in _tasks(rs):
                for setting in _setting_order(name, [r for r in rs if r["task"] == task]):
                    for r in sorted((r for r in rs if (r["task"], r["setting"]) == (task, setting)),
                                    key=lambda r: _sortable(r["seed"])):
                        d = _episodes_dir(r, roots)
                        if d is not None:
                            slug = re.sub(r"[^A-Za-z0-9._-]+", "_", setting)
                            clip = out / "clips" / f"{name}-{scale}-{task}-{slug}.gif"
                            wanted[(name, scale)].append((task, setting, dict(
                                episodes=[str(d / "episode_0.npz")], out=str(clip), **CLIP)))
                            break
    jobs = [j for v in wanted.values() for _, _, j in v]
    if not jobs:
        return {}, None
    try:
        render.check_output("clip.gif")
        if render.gl_off(render.subprocess_env().get("MUJOCO_GL")):
            raise render.RenderError(render.gl_off(render.subprocess_env().get("MUJOCO_GL")))
    except render.RenderError as e:
        return {}, f"Clips of the stored episodes: not drawn ({e})."
    newer = lambda j: Path(j["out"]).is_file() and (  # noqa: E731
        Path(j["out"]).stat().st_mtime >= Path(j["episodes"][0]).stat().st_mtime)
    results = {j["out"]: dict(ok=True) for j in jobs if newer(j)}
    results.update({r["out"]: r for r in render.run_jobs([j for j in jobs if j["out"] not in results])})
    if not any(r["ok"] for r in results.values()):
        why = next(iter(results.values()))["error"]
        return {}, f"Clips of the stored episodes: not drawn ({why})."
    lines: dict[tuple[str, str], list[str]] = {}
    for key, items in wanted.items():
        lines[key] = [f"Clips: the first {CLIP['steps']} control steps of episode 0 of the lowest seed (python -m "
                      "warpmb.render; reward obtained in blue, predicted in orange under each).", ""]
        for task in dict.fromkeys(t for t, _, _ in items):
            links = []
            for t, setting, job in items:
                r = results[job["out"]]
                if t == task:
                    rel = Path(job["out"]).relative_to(out).as_posix()
                    links.append(f"[{setting}]({rel})" if r["ok"] else f"{setting} (no clip: {r['error']})")
            lines[key] += [f"- {task}: " + " · ".join(links)]
        lines[key].append("")
    return lines, None


PLOTS = {"curves": plot_curves, "sweep": plot_sweep, "hist": plot_hist, "bars": plot_bars, "sources": plot_sources}


def merged_records(roots: Sequence[Path]) -> tuple[dict[str, list[dict]], dict[Path, tuple[int, int]], list[str]]:
    """The records of the stores ``roots`` by experiment (names sorted, records in store then path
    order). A job (experiment, job_id) is taken whole from the first store with any record of it, so a
    job's learning curve never mixes two runs. Also returns, per store, how many of its records were
    shadowed so and how many of those had another job_hash; and notes naming the (experiment, scale,
    setting, task, seed) found under different job ids in different stores (e.g. runs at other
    --snapshot-every), whose records are then pooled as separate seeds' would be."""
    owner: dict[tuple[str, str], tuple[int, str | None]] = {}  # job -> (first store with it, its job_hash)
    per_store = [read_records(root) for root in roots]
    for i, recs in enumerate(per_store):
        for rec in recs:
            owner.setdefault((rec["experiment"], rec["job_id"]), (i, rec.get("job_hash")))
    merged: dict[str, list[dict]] = defaultdict(list)
    shadowed: dict[Path, tuple[int, int]] = {}
    where: dict[tuple, set[tuple[int, str]]] = defaultdict(set)
    for i, (root, recs) in enumerate(zip(roots, per_store)):
        n = n_other = 0
        for rec in recs:
            first, job_hash = owner[(rec["experiment"], rec["job_id"])]
            if first != i:
                n, n_other = n + 1, n_other + (rec.get("job_hash") != job_hash)
                continue
            merged[rec["experiment"]].append(rec)
            where[(rec["experiment"], rec.get("scale"), rec.get("setting"), rec.get("task"), rec.get("seed"))].add(
                (i, rec["job_id"]))
        shadowed[Path(root)] = (n, n_other)
    pooled = [f"{e} {sc} {st!r} {t} seed {sd}: " + ", ".join(f"{j} ({roots[i]})" for i, j in sorted(v))
              for (e, sc, st, t, sd), v in sorted(where.items(), key=str) if len({j for _, j in v}) > 1]
    return dict(sorted(merged.items())), shadowed, pooled


def _distinct_stores(roots: Sequence[Path | str]) -> list[Path]:
    """``roots`` as paths, a store named twice (also as another path to the same folder) kept once."""
    out: dict[Path, Path] = {}  # resolved -> as given
    for r in map(Path, roots):
        out.setdefault(r.resolve(), r)
    return list(out.values())


def report(roots: Path | Sequence[Path], out: Path | None = None, with_clips: bool = True) -> Path:
    """Writes the figures, tables and ``index.md`` of the store(s) ``roots`` into ``out`` (default: the
    first store's ``report/``), with the clips of stored episodes unless ``with_clips`` is False;
    returns index.md."""
    roots = _distinct_stores([roots] if isinstance(roots, (str, Path)) else roots)
    if not roots:
        raise ValueError("report needs at least one store")
    by_experiment, shadowed, pooled = merged_records(roots)
    out = Path(out) if out is not None else roots[0] / "report"
    out.mkdir(parents=True, exist_ok=True)
    index = [f"# Ablation report: {', '.join(map(str, roots))}", ""]
    notes = [f"{n} records of {root} are shadowed by the same job's in an earlier store"
             + (f" ({n_other} of them with other settings)" if n_other else "")
             for root, (n, n_other) in shadowed.items() if n]
    if notes:
        index += ["; ".join(notes) + ".", ""]
    clip_lines, clip_notice = clips(by_experiment, roots, out) if with_clips else ({}, None)
    if clip_notice:
        print(f"warpmb.report: {clip_notice}", file=sys.stderr)
        index += [clip_notice, ""]
    if pooled:
        index += ["Pooled from several stores under different job ids (other settings, e.g. "
                  "--snapshot-every; counted as separate seeds):", ""] + [f"- {p}" for p in pooled] + [""]
    if not by_experiment:
        index.append("No records yet: run `python -m warpmb.ablate EXPERIMENT --out DIR` first.")
    for name, recs in by_experiment.items():
        exp = EXPERIMENTS.get(name)
        for scale in sorted({r["scale"] for r in recs}):
            rs = [r for r in recs if r["scale"] == scale]
            n_jobs = len({r["job_id"] for r in rs})
            n_done = len({r["job_id"] for r in rs if r.get("final")})
            index += [f"## {name} ({scale} scale)", "", exp.doc if exp else "", "",
                      f"{n_done} of the {n_jobs} jobs with records finished (reached their last snapshot), {len(rs)} records; "
                      f"made on {provenance(rs)}.", ""]
            diverged = sorted({r["job_id"] for r in rs if r.get("status") == "diverged"})
            if diverged:
                index += [f"Training diverged in: {', '.join(diverged)}.", ""]
            for kind in (exp.plots if exp else ("curves",)):
                stem = f"{name}-{scale}-{kind}"
                if kind == "table":
                    storage.write_text(out / f"{stem}.md", transfer_table(rs))
                    index += [f"[{stem}.md]({stem}.md)", "", transfer_table(rs)]
                elif kind == "curves" and not any(r["updates"] for r in rs):
                    continue
                else:
                    PLOTS[kind](name, rs, out / f"{stem}.png")
                    index += [f"![{stem}]({stem}.png)", ""]
            index += ["Final models: normalized reward mean (20th / 80th percentile over seeds and episodes).", "",
                      final_table(name, rs)]
            fields = mse_field_table(name, rs)
            if fields:
                index += ["Final models' 0.5 s multi-step MSE by observation field (mean over the field's "
                          "dimensions and the seeds; the MSE is the mean over all dimensions).", "", fields]
            index += clip_lines.get((name, scale), [])
    index += _dataset_section(roots, out)
    path = out / "index.md"
    storage.write_text(path, "\n".join(index) + "\n")
    return path


def _dataset_section(roots: Sequence[Path], out: Path) -> list[str]:
    """The report's datasets: every level of the stores' ``data/*`` with its coverage, a figure and a table."""
    from .published import level_row, table_coverage
    rows = []
    for root in roots:
        for meta in sorted(Path(root).glob("data/*/meta.json")):
            levels = json.loads(meta.read_text()).get("levels", {})
            rows += [level_row(m, meta.parent.name) for _, m in sorted(levels.items(), key=lambda kv: int(kv[0]))]
    if not rows:
        return []
    plot_coverage(rows, out / "datasets-coverage.png")
    return ["## Datasets", "", "What each level covers (warpmb.coverage).", "",
            "![datasets-coverage](datasets-coverage.png)", "", table_coverage(rows, None)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.report", description=__doc__.split("\n\n")[0])
    p.add_argument("store", type=Path, nargs="*",
                   help="results store(s) of python -m warpmb.ablate (their --out) or published study folders "
                        "(results/<study>); several are merged")
    p.add_argument("--out", type=Path, default=None, help="where figures go (default: the first STORE/report)")
    p.add_argument("--export", type=Path, default=None, metavar="DIR",
                   help="instead of a report, write the stores' records into the study folder DIR "
                        "(DIR/records.jsonl, and a DIR/study.json to edit where there is none)")
    p.add_argument("--published", type=Path, nargs=2, default=None, metavar=("RESULTS", "DOCS"),
                   help="redraw every published figure into RESULTS/<study>/ and rewrite the tables and figures "
                        "of DOCS/results.md (e.g. --published results docs); takes no STORE")
    p.add_argument("--no-clips", action="store_true",
                   help="leave out the clips of stored episodes (by default one per setting and task where the "
                        "store holds the final models' episodes and a GL backend works: python -m warpmb.render)")
    args = p.parse_args(argv)
    if args.published is not None and (args.store or args.export or args.out):
        p.error("--published takes no STORE, --out or --export")
    if args.published is None and not args.store:
        p.error("give at least one STORE, or --published RESULTS DOCS")
    for store in args.store:
        if not is_records_folder(store):
            p.error(f"{store} is not an ablation store: {store / 'records'} is missing "
                    f"(nor is it a published study with a records.jsonl)")
    from . import published
    if args.export is not None:
        try:
            path = published.export(args.store, args.export)
        except published.PublishError as e:
            p.error(str(e))
        print(f"warpmb.report: {path}", file=sys.stderr)
        return 0
    try:
        _plt()
    except ImportError:
        p.error("the report needs matplotlib: pip install 'warpmb[report]'")
    if args.published is not None:
        try:
            path = published.publish(*args.published)
        except published.PublishError as e:
            p.error(str(e))
    else:
        path = report(args.store, args.out, with_clips=not args.no_clips)
    print(f"warpmb.report: {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
