"""Published results: ``results/<study>/`` folders of records and figures, and the tables and figures
of ``docs/results.md`` drawn from them (``python -m warpmb.report --published results docs``).

A study folder holds::

    study.json      what the study is and what is drawn from it (below)
    records.jsonl   its records, one JSON object a line: the fields of the ablation runner's records
                    that tables and figures are drawn from (``compact``), or rows of another kind
                    (a dataset's levels: ``kind: "level"``)
    *.png           the figures drawn from them

and its ``study.json``::

    {"title": "det-vs-stoch at the small scale (Fig. 2), NVIDIA H200, 2026-12-20",
     "commands": ["python -m warpmb.ablate det-vs-stoch --scale small ..."],
     "tables": [{"kind": "models"}, {"kind": "mse_fields"}],
     "figures": [{"kind": "curves"}],
     "paper": {"walker-walk": 920.9}}

A table or figure may name ``experiment``, ``settings`` (labels) and ``tasks`` to draw from part of
the records, and a table its ``caption``; ``paper`` (optional) gives the paper's number per task for
the ``tasks`` table. Table kinds are the functions of ``TABLES`` (records, study -> markdown), figure
kinds the report's plots (``warpmb.figures.PLOTS``, one per experiment and scale) and the study figures
of ``FIGURES`` (records, study, path): a new kind of table or figure is one function there, a new
study one folder. ``python -m warpmb.report STORE... --export results/NAME`` writes a
store's records into a new folder, with a study.json to edit; ``--published`` then draws its figures
and appends its section to docs/results.md.

In docs/results.md each study's generated part lies between ``<!-- report: NAME -->`` and
``<!-- /report -->``: the provenance (devices and dates of its records), its commands, tables and
figures. Everything outside those lines is prose, kept as written.
"""

from __future__ import annotations

import json
import os
import re
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import figures, report, storage
from .experiments import EXPERIMENTS
from .results import RECORDS_FILE, read_records

STUDY_FILE = "study.json"
RESULTS_MD = "results.md"
COMPACT_FIELDS = (
    "experiment", "job_id", "job_hash", "scale", "task", "train_task", "setting", "model", "data_source", "x", "seed",
    "checkpoint", "updates", "final", "status", "device_name", "date", "backend",
    "normalized_reward_mean", "normalized_reward_p20", "normalized_reward_p80", "dmc_return_mean",
    "episode_rewards", "reward_discrepancy_mean", "horizon_reward_discrepancy_mean", "n_diverged",
    "mse", "mse_train", "mse_per_dim", "mse_lying", "mse_lying_starts", "mse_pooled",
    "mse_pooled_sources", "mse_pooled_by_source", "mse_pooled_left_out", "mse_pooled_missing", "mse_lying_pooled",
    "mse_lying_pooled_by_source", "reward_discrepancy_hist", "max_steps",
    "wall_time_s")
"""What a published record keeps of a store's record (the settings stay in the store: ``job_hash``
names them)."""


class PublishError(ValueError):
    """A results folder, study.json or docs file that cannot be published as it is (names what and why)."""


_BLOCK = re.compile(r"<!-- report: (\S+) -->\n.*?<!-- /report -->", re.S)


def _round(value, digits: int = 7):
    """``value`` with every float rounded to ``digits`` significant digits (float32's precision)."""
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, list):
        return [_round(v, digits) for v in value]
    if isinstance(value, dict):
        return {k: _round(v, digits) for k, v in value.items()}
    return value


def compact(rec: dict) -> dict:
    """A store record cut to ``COMPACT_FIELDS``, its floats to 7 significant digits: a histogram of
    equal bins keeps its ``range`` instead of its edges (``read_records`` gives the edges back)."""
    out = {k: rec[k] for k in COMPACT_FIELDS if k in rec}
    steps = rec.get("settings", {}).get("evaluation", {}).get("max_steps")
    if steps is not None and "max_steps" not in out:
        out["max_steps"] = steps
    hist = out.get("reward_discrepancy_hist")
    if hist and "edges" in hist:
        edges = np.asarray(hist["edges"], dtype=np.float64)
        if np.allclose(np.diff(edges), (edges[-1] - edges[0]) / (len(edges) - 1)):
            out["reward_discrepancy_hist"] = {"range": [float(edges[0]), float(edges[-1])],
                                              **{k: v for k, v in hist.items() if k != "edges"}}
    return _round(out)


def write_records(folder: Path, records: Sequence[dict]) -> Path:
    """Writes ``folder/records.jsonl`` (one record a line, keys in order) atomically."""
    text = "".join(json.dumps(r, allow_nan=True) + "\n" for r in records)
    path = Path(folder) / RECORDS_FILE
    storage.write_text(path, text)
    return path


def level_row(level_meta: dict, dataset: str) -> dict:
    """A dataset level's metadata (a level file's, or meta.json's ``levels[k]``) as a published row of
    kind "level": its returns and, where recorded, its coverage (warpmb.coverage)."""
    m = level_meta
    row = dict(kind="level", dataset=dataset, task=m["task"], level=int(m["level"]), n_episodes=m["n_episodes"],
               n_steps=m["max_steps"], backend=m.get("backend"), return_min=m["return_min"],
               return_mean=m["return_mean"], return_max=m["return_max"], returns=m.get("returns"),
               coverage=m.get("coverage"), wall_time_s=m.get("wall_time_s"), device_name=m.get("device_name"),
               date=m.get("date"))
    return _round({k: v for k, v in row.items() if v is not None})


def _meta_level_rows(meta: Path) -> list[dict]:
    """The rows of kind "level" of the dataset whose meta.json is ``meta`` (named by its folder)."""
    levels = json.loads(meta.read_text()).get("levels", {})
    return [level_row(m, meta.parent.name) for _, m in sorted(levels.items(), key=lambda kv: int(kv[0]))]


def recorded_data_paths(records: Sequence[dict]) -> list[str]:
    """The training-data folders the records name (``data_path``; e.g. datasets read with ablate's
    --data-root, outside any store), each once, in order."""
    return list(dict.fromkeys(r["data_path"] for r in records if r.get("data_path")))


def dataset_level_rows(roots: Sequence[Path], data_paths: Sequence[str | Path] = ()) -> list[dict]:
    """The levels of every dataset the stores ``roots`` collected (``data/*/meta.json``) as rows of kind
    "level" (level_row), by store, dataset folder and level; a published study folder among ``roots``
    gives its own rows of kind "level"; then those of the dataset folders ``data_paths`` (their
    meta.json; a folder not there is skipped). A level found in several places is taken from the first."""
    found: list[dict] = []
    for root in roots:
        if (Path(root) / RECORDS_FILE).is_file():
            found += [r for r in read_records(root) if r.get("kind") == "level"]
        else:
            found += [r for meta in sorted(Path(root).glob("data/*/meta.json")) for r in _meta_level_rows(meta)]
    metas = [Path(folder) / "meta.json" for folder in data_paths]
    found += [r for meta in metas if meta.is_file() for r in _meta_level_rows(meta)]
    rows: dict[tuple, dict] = {}  # (dataset, task, level) -> the first row found, as jobs are merged
    for r in found:
        rows.setdefault((r["dataset"], r["task"], r["level"]), r)
    return list(rows.values())


def export(roots: Sequence[Path], folder: Path) -> Path:
    """The records of the stores ``roots`` (merged as the report merges them) compacted into
    ``folder/records.jsonl``, followed by the levels of the datasets the stores collected (``data/*/``,
    rows of kind "level") and of those the records trained on elsewhere (``data_path``, e.g. --data-root);
    a ``study.json`` naming the experiments' figures is written beside them where there is none. Returns
    the records file."""
    roots = report._distinct_stores(roots)
    by_experiment, _, _ = report.merged_records(roots)
    raw = [r for recs in by_experiment.values() for r in recs]
    records = [compact(r) for r in raw]
    if not records:
        raise PublishError(f"no records in {', '.join(map(str, roots))}")
    data_paths = recorded_data_paths(raw)
    for data in data_paths:
        if not (Path(data) / "meta.json").is_file():
            print(f"warpmb.report: note: the training data {data} that records name are not there; their levels "
                  "are left out (add a store or study that has them)", file=sys.stderr)
    records += dataset_level_rows(roots, data_paths)
    folder = Path(folder)
    path = write_records(folder, records)
    if not (folder / STUDY_FILE).exists():
        plots = dict.fromkeys(k for e in by_experiment
                              for k in (EXPERIMENTS[e].plots if e in EXPERIMENTS else ("curves",)))
        storage.write_json(folder / STUDY_FILE, dict(
            title=f"{', '.join(by_experiment)}, {figures.provenance(records)}",
            commands=[], tables=[{"kind": "models"}],
            figures=[{"kind": k} for k in plots if k != "table"]))
    return path


@dataclass
class Study:
    """A published study: its folder's name, the folder, its study.json and its records."""

    name: str
    path: Path
    spec: dict
    records: list[dict]

    @classmethod
    def load(cls, path: Path) -> "Study":
        path = Path(path)
        try:
            spec = json.loads((path / STUDY_FILE).read_text())
        except FileNotFoundError as e:
            raise PublishError(f"{path} is not a published study: {STUDY_FILE} is missing") from e
        except json.JSONDecodeError as e:
            raise PublishError(f"{path / STUDY_FILE} is corrupt: {e}") from e
        if not (path / RECORDS_FILE).is_file():
            raise PublishError(f"{path} is not a published study: {RECORDS_FILE} is missing")
        try:
            records = read_records(path)
        except ValueError as e:
            raise PublishError(str(e)) from e
        return cls(path.name, path, spec, records)

    def select(self, part: dict) -> list[dict]:
        """The records that ``part`` (a table or figure of study.json) draws from."""
        recs = self.records
        for key, field in (("experiment", "experiment"), ("settings", "setting"), ("tasks", "task")):
            if key in part:
                want = {part[key]} if isinstance(part[key], str) else set(part[key])
                recs = [r for r in recs if r.get(field) in want]
        return recs


def studies(results: Path) -> list[Study]:
    """Every study folder under ``results`` (those with a study.json), by name."""
    return [Study.load(p.parent) for p in sorted(Path(results).glob(f"*/{STUDY_FILE}"))]


# ----------------------------------------------------------------------------------------- tables
def _labels(records: list[dict]) -> list[str]:
    """Setting labels: the experiment grid's order first, then the others in the order they appear."""
    seen = list(dict.fromkeys(r["setting"] for r in records))
    exp = EXPERIMENTS.get(records[0].get("experiment", "")) if records else None
    order = [] if exp is None else [s.label for s, _ in exp.grid(tuple(dict.fromkeys(r["task"] for r in records)))]
    return list(dict.fromkeys([lab for lab in order if lab in seen] + seen))


def _mean(values) -> float:
    v = [float(x) for x in values if x is not None and np.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


def _fmt(x: float, spec: str) -> str:
    return "-" if not np.isfinite(x) else format(x, spec)


def _provenance_column(records: list[dict]) -> bool:
    """Whether a table needs a per-row 'made on' column: its records come from several devices or dates."""
    return len({(r.get("device_name"), r.get("date")) for r in records}) > 1


def _rewards(rs: list[dict]) -> list[float]:
    return [x for r in rs for x in r["episode_rewards"]]


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _steps(rs: list[dict]) -> str:
    """' of 1000 steps': how many control steps the records' episodes had, where recorded."""
    steps = sorted({r["max_steps"] for r in rs if r.get("max_steps")})
    return f" of {'/'.join(map(str, steps))} steps" if steps else ""


def _episodes(rs: list[dict]) -> str:
    """'3 x 2 of 1000 steps': seeds x episodes."""
    seeds = {r["seed"] for r in rs}
    n = [len(r["episode_rewards"]) for r in rs]
    same = len(set(n)) == 1 and len(rs) == len(seeds)
    return (f"{len(seeds)} x {n[0]}" if same else f"{len(seeds)} seeds, {sum(n)} episodes") + _steps(rs)


def table_models(records: list[dict], study: Study) -> str:
    """One row per task and setting of the final records: normalized reward over seeds and episodes,
    per seed, multi-step MSE and horizon reward discrepancy (means over seeds)."""
    final = figures._final(records)
    made_on = _provenance_column(final)
    head = ["task", "setting", "normalized reward, mean (20th / 80th pct.)", "per seed", "multi-step MSE",
            "horizon reward discrepancy", "seeds x episodes"] + (["made on"] if made_on else [])
    lines = [_row(head), "|---|---|---:|---|---:|---:|---|" + ("---|" if made_on else "")]
    for task in figures._tasks(final):
        rt = [r for r in final if r["task"] == task]
        for lab in _labels(rt):
            rs = sorted((r for r in rt if r["setting"] == lab), key=lambda r: r["seed"])
            m, lo, hi = figures._stats(_rewards(rs))
            by_seed = defaultdict(list)
            for r in rs:
                by_seed[r["seed"]].extend(r["episode_rewards"])
            per_seed = ", ".join(f"{np.mean(v):.1f}" for _, v in sorted(by_seed.items())) if len(by_seed) > 1 else ""
            cells = [task, lab, f"{m:.1f} ({lo:.1f} / {hi:.1f})", per_seed,
                     _fmt(_mean(r.get("mse") for r in rs), ".3g"),
                     _fmt(_mean(r.get("horizon_reward_discrepancy_mean") for r in rs), "+.2f"), _episodes(rs)]
            lines.append(_row(cells + ([figures.provenance(rs)] if made_on else [])))
    return "\n".join(lines) + "\n"


def table_headline(records: list[dict], study: Study) -> str:
    """Tasks as rows, the true model and the det and stoch ensembles as columns: the final models'
    normalized reward, mean over seeds and episodes."""
    final = figures._final(records)
    models = [m for m in ("true", "det", "stoch") if any(r["model"] == m for r in final)]
    names = {"true": "true model", "det": "det. ensemble", "stoch": "stoch. ensemble"}
    lines = [_row(["task"] + [names[m] for m in models]), "|---|" + "---:|" * len(models)]
    for task in figures._tasks(final):
        means = [figures._stats(_rewards([r for r in final if r["task"] == task and r["model"] == m]))[0]
                 for m in models]
        lines.append(_row([task] + [_fmt(x, ".1f") for x in means]))
    return "\n".join(lines) + "\n"


def table_tasks(records: list[dict], study: Study) -> str:
    """One row per task (one model, e.g. the true model's planner): normalized reward, dm_control's
    return, episodes, the paper's number where study.json gives it, wall time where recorded."""
    paper = study.spec.get("paper", {})
    wall = any(r.get("wall_time_s") for r in records)
    head = ["task", "normalized reward, mean (20th / 80th pct.)", "dm_control return (mean)", "episodes"]
    head += (["paper"] if paper else []) + (["wall time [s]"] if wall else [])
    lines = [_row(head), "|---|" + "---:|" * (len(head) - 1)]
    for task in dict.fromkeys(r["task"] for r in records):
        rs = [r for r in records if r["task"] == task]
        m, lo, hi = figures._stats(_rewards(rs))
        cells = [task, f"{m:.1f} ({lo:.1f} / {hi:.1f})", _fmt(_mean(r.get("dmc_return_mean") for r in rs), ".1f"),
                 f"{len(_rewards(rs))}{_steps(rs)}"]
        cells += [str(paper.get(task, "-"))] if paper else []
        cells += [_fmt(sum(r.get("wall_time_s") or 0 for r in rs), ".0f")] if wall else []
        lines.append(_row(cells))
    return "\n".join(lines) + "\n"


def table_by_updates(records: list[dict], study: Study) -> str:
    """One row per task and setting, one column per evaluated snapshot: normalized reward, mean over
    seeds and episodes (the true model's in every column)."""
    ok = [r for r in records if r.get("status") == "ok"]
    updates = sorted({r["updates"] for r in ok if r["updates"] is not None})
    names = [f"{u // 1000}k updates" if u % 1000 == 0 else f"{u} updates" for u in updates]
    lines = [_row(["task", "setting", *names, "seeds"]), "|---|---|" + "---:|" * (len(updates) + 1)]
    for task in figures._tasks(ok):
        rt = [r for r in ok if r["task"] == task]
        for lab in _labels(rt):
            rs = [r for r in rt if r["setting"] == lab]
            at = [rs if rs[0]["updates"] is None else [r for r in rs if r["updates"] == u] for u in updates]
            cells = [_fmt(figures._stats(_rewards(part))[0], ".1f") for part in at]
            lines.append(_row([task, lab, *cells, str(len({r["seed"] for r in rs}))]))
    return "\n".join(lines) + "\n"


def table_levels(records: list[dict], study: Study) -> str:
    """A dataset's competence levels (records of kind "level"): normalized return min / mean / max of
    each level's episodes, one row per task (and device, where several collected it)."""
    rows = [r for r in records if r.get("kind") == "level"]
    levels = sorted({r["level"] for r in rows})
    made_on = len({r.get("device_name") for r in rows}) > 1
    head = ["task", "episodes x steps"] + [f"level {lv}" for lv in levels] + (["collected on"] if made_on else [])
    lines = [_row(head), "|---|---|" + "---|" * (len(levels) + made_on)]
    for key, rs in _datasets(rows):
        by = {r["level"]: r for r in rs}
        cells = [f"{by[lv]['return_min']:.1f} / {by[lv]['return_mean']:.1f} / {by[lv]['return_max']:.1f}"
                 if lv in by else "-" for lv in levels]
        cells += [figures.provenance(rs)] if made_on else []
        lines.append(_row([key, f"{rs[0]['n_episodes']} x {rs[0]['n_steps']}", *cells]))
    return "\n".join(lines) + "\n"


def table_coverage(records: list[dict], study: Study | None) -> str:
    """One row per dataset level (records of kind "level"): episodes, return min / mean / max and what the
    level covers (warpmb.coverage: lying share and get-ups for walker and humanoid, spinner contact for
    finger); levels whose mean returns lie within 5% of another's are marked 'flat'."""
    from .coverage import flat_levels
    rows = [r for r in records if r.get("kind") == "level"]
    lines = [_row(["dataset", "level", "episodes x steps", "return min / mean / max", "torso below 0.8 m",
                   "get-ups", "falls", "tip on the spinner", "spread"]), "|---|---|---|---|---|---|---|---|---|"]
    pct = lambda c, k: f"{100 * c[k]:.1f}%" if k in c else "-"  # noqa: E731
    for key, rs in _datasets(rows):
        rs = sorted(rs, key=lambda r: r["level"])
        flat = {lv for pair in flat_levels({r["level"]: r["return_mean"] for r in rs}) for lv in pair}
        for r in rs:
            c = r.get("coverage") or {}
            lines.append(_row([key, str(r["level"]), f"{r['n_episodes']} x {r['n_steps']}",
                               f"{r['return_min']:.1f} / {r['return_mean']:.1f} / {r['return_max']:.1f}",
                               pct(c, "lying_share"), str(c.get("getups", "-")), str(c.get("falls", "-")),
                               pct(c, "contact_share"), "flat" if r["level"] in flat else ""]))
    return "\n".join(lines) + "\n"


def figure_level_coverage(records: list[dict], study: Study, path: Path) -> None:
    """The levels' return spread and coverage (warpmb.figures.plot_coverage)."""
    figures.plot_coverage([r for r in records if r.get("kind") == "level"], path)


def _datasets(rows: list[dict]) -> list[tuple[str, list[dict]]]:
    """Level rows by dataset (task, dataset folder, collecting device), each named by its task, with the
    dataset's folder name where a task has several (the device shows in the 'collected on' column)."""
    groups = defaultdict(list)
    for r in rows:
        groups[(r["task"], r.get("dataset"), r.get("device_name"))].append(r)
    names = {task: {k[1] for k in groups if k[0] == task} for task, _, _ in groups}
    return [(task + (f" ({dataset})" if len(names[task]) > 1 else ""), rs)
            for (task, dataset, _), rs in groups.items()]


def _experiment(records: list[dict]) -> str:
    return records[0].get("experiment", "") if records else ""


TABLES: dict[str, Callable[[list[dict], Study], str]] = {
    "models": table_models,
    "headline": table_headline,
    "tasks": table_tasks,
    "by_updates": table_by_updates,
    "levels": table_levels,
    "coverage": table_coverage,
    "final": lambda recs, st: report.final_table(_experiment(recs), recs),
    "mse_fields": lambda recs, st: report.mse_field_table(_experiment(recs), recs),
    "transfer": lambda recs, st: report.transfer_table(recs),
}
CAPTIONS = {
    "models": "Final models: normalized reward (1000 = the task's maximum), mean (20th / 80th percentile) over "
              "seeds and episodes, and per seed; 0.5 s multi-step MSE (normalized by the data variance) and "
              "horizon reward discrepancy (predicted minus obtained reward per step over the plan), means over seeds.",
    "headline": "Final models' normalized reward, mean over seeds and episodes.",
    "tasks": "Normalized reward (1000 = the task's maximum) and dm_control's own return of the same episodes.",
    "by_updates": "Normalized reward at each evaluated snapshot, mean over seeds and episodes.",
    "levels": "Normalized return of each level's episodes (1000 x the mean per-step reward): min / mean / max.",
    "coverage": "What each level covers: return spread, the share of steps with the torso below 0.8 m and the "
                "get-ups and falls (walker, humanoid), the share of steps with the fingertip on the spinner "
                "(finger); 'flat': the level's mean return lies within 5% of another level's.",
    "final": "Final models: normalized reward mean (20th / 80th percentile over seeds and episodes).",
    "mse_fields": "Final models' 0.5 s multi-step MSE by observation field (mean over the field's dimensions "
                  "and the seeds).",
    "transfer": "20th percentile / mean / 80th percentile over seeds and episodes.",
}


# ---------------------------------------------------------------------------------------- figures
def figure_level_returns(records: list[dict], study: Study, path: Path) -> None:
    """A dataset's levels (rows of kind "level"): each episode's normalized return per level, a panel
    per dataset."""
    plt = figures._plt()
    rows = [r for r in records if r.get("kind") == "level" and r.get("returns")]
    panels = _datasets(rows)
    several_devices = len({r.get("device_name") for r in rows}) > 1
    n_cols = min(4, max(1, len(panels)))
    fig, axes = figures._axes(plt, -(-len(panels) // n_cols) or 1, n_cols)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (name, rs) in zip(axes.flat, panels):
        rs = sorted(rs, key=lambda r: r["level"])
        ax.boxplot([r["returns"] for r in rs], positions=[r["level"] for r in rs], widths=0.5)
        for r in rs:
            ax.plot([r["level"]] * len(r["returns"]), r["returns"], ".", color="gray", ms=3, alpha=0.6)
        ax.set_title(f"{name}\n{rs[0].get('device_name')}" if several_devices else name, fontsize=9)
        ax.set_xlabel("competence level")
        ax.set_ylabel("normalized return (episode)")
        ax.set_ylim(*figures.REWARD_YLIM)
    figures._title(fig, "dataset levels: each episode's normalized return", rows)
    figures._save(fig, path)


FIGURES: dict[str, Callable[[list[dict], Study, Path], None]] = {
    "level_returns": figure_level_returns,
    "level_coverage": figure_level_coverage,
}
"""Figures of a whole study (drawn once from its selected records, ``<kind>.png``), beside the report's
per-experiment plots (``warpmb.figures.PLOTS``, one per experiment and scale)."""


def draw_figures(study: Study, draw: bool = True) -> list[Path]:
    """Draws every figure of ``study`` into its folder (with ``draw`` False: only names them): a report
    plot once per (experiment, scale) of its records, ``<experiment>-<scale>-<kind>.png``; a study
    figure (FIGURES) once, ``<kind>.png``."""
    paths = []
    for part in study.spec.get("figures", []):
        kind = part["kind"]
        if kind in FIGURES:
            path = study.path / f"{kind}.png"
            if draw:
                FIGURES[kind](study.select(part), study, path)
            paths.append(path)
            continue
        if kind not in figures.PLOTS:
            raise PublishError(f"{study.path / STUDY_FILE}: figure kind {kind!r}; known: "
                               f"{', '.join([*figures.PLOTS, *FIGURES])}")
        recs = [r for r in study.select(part) if "experiment" in r]
        for exp, scale in dict.fromkeys((r["experiment"], r.get("scale")) for r in recs):
            rs = [r for r in recs if r["experiment"] == exp and r.get("scale") == scale]
            if kind == "curves" and not any(r.get("updates") for r in rs):
                continue
            path = study.path / f"{exp}-{scale}-{kind}.png"
            if draw:
                figures.PLOTS[kind](exp, rs, path)
            paths.append(path)
    return paths


# ---------------------------------------------------------------------------------- docs/results.md
def _link(path: Path, md_dir: Path) -> str:
    return Path(os.path.relpath(path, md_dir)).as_posix()


def block(study: Study, md_dir: Path, draw: bool = True) -> str:
    """The generated part of ``study``'s section of a markdown file in ``md_dir``, markers included."""
    recs = study.records
    shown = f"{study.path.parent.name}/{study.name}/{RECORDS_FILE}"
    out = [f"<!-- report: {study.name} -->",
           f"Made on {figures.provenance(recs)}; records: [`{shown}`]({_link(study.path / RECORDS_FILE, md_dir)}).", ""]
    if study.spec.get("commands"):
        out += ["```bash", *study.spec["commands"], "```", ""]
    for part in study.spec.get("tables", []):
        kind = part["kind"]
        if kind not in TABLES:
            raise PublishError(f"{study.path / STUDY_FILE}: table kind {kind!r}; known: {', '.join(TABLES)}")
        table = TABLES[kind](study.select(part), study)
        if table:
            out += [part.get("caption", CAPTIONS.get(kind, "")), "", table]
    for path in draw_figures(study, draw):
        out += [f"![{path.stem}]({_link(path, md_dir)})", ""]
    return "\n".join(out).rstrip("\n") + "\n<!-- /report -->"


def render(text: str, found: Sequence[Study], md_dir: Path, draw: bool = True) -> str:
    """``text`` with every study's block regenerated; a study without a block gets a section at the end.
    A block naming no study under the results folder is refused (a study folder was renamed or removed)."""
    by_name = {s.name: s for s in found}
    unknown = [m for m in _BLOCK.findall(text) if m not in by_name]
    if unknown:
        raise PublishError(f"{', '.join(unknown)}: no such study (no study.json under the results folder)")
    text = _BLOCK.sub(lambda m: block(by_name[m.group(1)], md_dir, draw), text)
    present = set(_BLOCK.findall(text))
    for s in found:
        if s.name not in present:
            text = text.rstrip("\n") + f"\n\n## {s.spec.get('title', s.name)}\n\n{block(s, md_dir, draw)}\n"
    return text


def publish(results: Path, docs: Path, draw: bool = True) -> Path:
    """Draws every study's figures under ``results`` and rewrites the generated parts of
    ``docs/results.md`` (created where missing); returns it."""
    found = studies(results)
    if not found:
        raise PublishError(f"{results} holds no study (no */{STUDY_FILE})")
    path = Path(docs) / RESULTS_MD
    text = path.read_text() if path.exists() else "# Results\n"
    storage.write_text(path, render(text, found, path.parent, draw))
    return path
