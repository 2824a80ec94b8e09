"""Figures and tables of ablation stores: ``python -m warpmb.report DIR [DIR ...] [--out DIR/report]``.

For every experiment (and scale) in ``DIR/records`` (warpmb.results), the figures its
``Experiment.plots`` name (warpmb.figures: ``curves``, ``sweep``, ``bars``, ``hist``, ``sources``) and,
for ``table``, the walker-transfer table (20th percentile / mean / 80th percentile) in markdown.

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
import re
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import storage
from .experiments import EXPERIMENTS
from .figures import _MODEL_ORDER, PLOTS, _final, _plt, _setting_order, _sortable, _stats, _tasks, plot_coverage, provenance
from .results import is_records_folder, read_records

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




def merged_records(roots: Sequence[Path]) -> tuple[dict[str, list[dict]], dict[Path, tuple[int, int]], list[str]]:
    """The records of the stores ``roots`` by experiment (names sorted, records in store then path
    order). A job (experiment, job_id) is taken whole from the first store with any record of it, so a
    job's learning curve never mixes two runs. Also returns, per store, how many of its records were
    shadowed so and how many of those had another job_hash; and notes naming the (experiment, scale,
    setting, task, seed) found under different job ids in different stores (e.g. runs at other
    --snapshot-every), whose records are then pooled as separate seeds' would be."""
    owner: dict[tuple[str, str], tuple[int, str | None]] = {}  # job -> (first store with it, its job_hash)
    # (a published study's rows of other kinds, e.g. its datasets' levels, are no job's records)
    per_store = [[r for r in read_records(root) if "kind" not in r] for root in roots]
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
    index += _dataset_section(roots, out, [r for recs in by_experiment.values() for r in recs])
    path = out / "index.md"
    storage.write_text(path, "\n".join(index) + "\n")
    return path


def _dataset_section(roots: Sequence[Path], out: Path, records: Sequence[dict] = ()) -> list[str]:
    """The report's datasets: every level of the stores' ``data/*`` and of the other training-data folders
    the ``records`` name (``data_path``, e.g. --data-root) with its coverage, a figure and a table."""
    from .published import dataset_level_rows, recorded_data_paths, table_coverage
    rows = dataset_level_rows(roots, recorded_data_paths(records))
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
