"""The report's figures: one function per kind of plot, each drawing an experiment's records into a PNG.

- ``curves``: normalized reward against gradient updates, one line per setting (mean over seeds and
  evaluation episodes, 20/80 percentile band), the true model as a horizontal band; below, the 0.5 s
  multi-step MSE against updates.
- ``sweep``: the final models' normalized reward against the setting's value, one line per model type.
- ``bars``: the final models' reward, one bar per setting.
- ``hist``: histograms of the reward discrepancy (predicted minus observed reward) of the final models.
- ``sources``: the data-source ablation's reward and test MSE per data source.
- ``plot_coverage``: what each dataset level covers (warpmb.coverage).

``PLOTS`` maps a kind (warpmb.experiments.Experiment.plots) to its function.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from . import storage
from .experiments import DATA_SOURCES, EXPERIMENTS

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


def plot_sources(experiment: str, records: list[dict], path: Path) -> None:
    """The data-source ablation: per task (columns) the final models' reward (top) and 0.5 s multi-step test
    MSE (bottom) per data source, det and stoch side by side (mean over seeds, each seed a dot); for walker
    and humanoid the MSE from lying start states (torso below 0.8 m) hatched beside it. The true model's
    reward is the dashed line. The MSE is on every source's test split pooled, under their pooled
    variance (``mse_pooled``: one yardstick for all sources), where every model of the task has it over
    the same sources (``mse_pooled_sources``: the experiment's sources); else each source's MSE on its own
    test split, normalised by its own training data."""
    plt = _plt()
    final = _final(records)
    tasks = _tasks(final)
    fig, axes = _axes(plt, 2, max(1, len(tasks)))
    for col, task in enumerate(tasks):
        rec_t = [r for r in final if r["task"] == task]
        sources = sorted(dict.fromkeys(r.get("data_source", "mpc") for r in rec_t if r["model"] != "true"),
                         key=lambda src: DATA_SOURCES.index(src) if src in DATA_SOURCES else len(DATA_SOURCES))
        models = [m for m in ("det", "stoch") if any(r["model"] == m for r in rec_t)]
        learned = [r for r in rec_t if r["model"] != "true"]  # pooled over one set of sources, or not at all
        pooled = (all(r.get("mse_pooled") is not None for r in learned)
                  and len({tuple(r.get("mse_pooled_sources") or ()) for r in learned}) == 1)
        mse_key, lying_key = ("mse_pooled", "mse_lying_pooled") if pooled else ("mse", "mse_lying")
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
                mse = [r[mse_key] for r in rs if r.get(mse_key) is not None]
                lying = [r[lying_key] for r in rs if r.get(lying_key) is not None]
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
        bottom.set_ylabel("0.5 s multi-step MSE, " + ("all sources' test splits" if pooled else "own test split"))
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


PLOTS = {"curves": plot_curves, "sweep": plot_sweep, "hist": plot_hist, "bars": plot_bars, "sources": plot_sources}
