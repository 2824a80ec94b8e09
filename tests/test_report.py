"""python -m warpmb.report on a store of hand-made records: figures, the walker-transfer table, index.md;
and the published studies: results/<study> folders and the tables and figures of docs/results.md."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from warpmb import figures, published, report
from warpmb.jobs import HIST_EDGES
from warpmb.results import Store, checkpoint_name

pytest.importorskip("matplotlib")
REPO = Path(__file__).resolve().parents[1]


def _rec(experiment, task, setting, model, seed, updates, rewards, *, final, x=None, train_task=None, mse=0.5):
    counts = np.histogram(np.random.default_rng(seed).normal(0.05, 0.1, 200), HIST_EDGES)[0]
    return dict(experiment=experiment, job_id=f"smoke-{task}-{setting}-seed{seed}", checkpoint=checkpoint_name(updates),
                job_hash="h", scale="smoke", task=task, train_task=train_task or task, setting=setting, model=model,
                x=x, seed=seed, updates=updates, final=final, status="ok", episode_rewards=list(rewards),
                normalized_reward_mean=float(np.mean(rewards)), mse=None if model == "true" else mse,
                reward_discrepancy_hist=dict(edges=HIST_EDGES.tolist(), counts=counts.tolist(), n_nonfinite=0),
                device_name="CPU: test", date="2026-12-13" if seed == 0 else "2026-12-15")


@pytest.fixture
def store(tmp_path):
    st = Store(tmp_path / "store")
    for task in ("cartpole-swingup", "walker-walk"):
        for seed in (0, 1):
            st.write(_rec("det-vs-stoch", task, "true", "true", seed, None, [800, 820], final=True))
            for model, base in (("det", 500), ("stoch", 300)):
                for u in (100, 200):
                    st.write(_rec("det-vs-stoch", task, model, model, seed, u, [base + u + seed, base + u + 10],
                                  final=u == 200, mse=1.0 / u))
            for r in (0.01, 0.02, 0.04):
                st.write(_rec("replan-interval", task, f"det replan={r:g}s", "det", seed, 200, [600 - 1000 * r],
                              final=True, x=r))
    for src in ("walker-stand", "walker-walk"):
        for dst in ("walker-stand", "walker-walk"):
            st.write(_rec("walker-transfer", dst, f"det from {src}", "det", 0, 200, [100, 200, 300, 400, 500],
                          final=True, train_task=src, x=src))
    st.write(_rec("walker-transfer", "walker-walk", "true", "true", 0, None, [900], final=True))
    st.write(_rec("reward-discrepancy", "cartpole-swingup", "det", "det", 0, 200, [1], final=True))
    return st.root


def test_report_writes_every_figure_and_an_index(store):
    index = report.report(store)
    out = index.parent
    assert index == store / "report" / "index.md"
    for f in ("det-vs-stoch-smoke-curves.png", "replan-interval-smoke-sweep.png", "reward-discrepancy-smoke-hist.png"):
        assert (out / f).stat().st_size > 5000, f
        assert f"![{f[:-4]}]({f})" in index.read_text()
    text = index.read_text()
    section = text.split("## det-vs-stoch (smoke scale)")[1].split("\n## ")[0]
    assert ("12 of the 12 jobs with records finished (reached their last snapshot), 20 records; "
            "made on CPU: test, 2026-12-13 to 2026-12-15.") in section
    assert figures.provenance([dict(device_name="GPU")]) == "GPU, date not recorded"
    # the final table pools the seeds' episodes: det on cartpole at 200 updates: 700, 710, 701, 710
    assert "| det | 705.2 (" in text
    table = (out / "walker-transfer-smoke-table.md").read_text()
    lines = table.splitlines()
    assert lines[0] == "| train task | model | walker-stand: p20 / mean / p80 | walker-walk: p20 / mean / p80 |"
    assert lines[2] == "| walker-stand | deterministic ensemble | **180.0 / 300.0 / 420.0** | 180.0 / 300.0 / 420.0 |"
    assert lines[-1] == "| - | true model | - | 900.0 / 900.0 / 900.0 |"


def test_report_cli_refuses_a_folder_that_is_no_store(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        report.main([str(tmp_path)])
    assert e.value.code == 2 and "is not an ablation store" in capsys.readouterr().err


def test_report_cli(store, tmp_path):
    assert report.main([str(store), "--out", str(tmp_path / "r")]) == 0
    assert (tmp_path / "r" / "index.md").is_file()


def test_a_sweep_draws_a_model_without_x_values_as_a_reference_line(tmp_path, monkeypatch):
    """disagreement-penalty: the true model (no x) is a horizontal line, the penalties a numeric axis."""
    recs = [_rec("disagreement-penalty", "finger-spin", "true", "true", 0, None, [900, 1000], final=True)]
    recs += [_rec("disagreement-penalty", "finger-spin", f"det penalty={lam:g}", "det", 0, 100, [200 + 100 * lam],
                  final=True, x=lam) for lam in (0.0, 0.3, 1.0, 3.0)]
    figs = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: figs.append(fig))
    figures.plot_sweep("disagreement-penalty", recs, tmp_path / "s.png")
    (ax,) = figs[0].axes
    by_label = {ln.get_label(): ln for ln in ax.get_lines()}
    assert list(by_label["det"].get_xdata()) == [0.0, 0.3, 1.0, 3.0]
    assert list(by_label["det"].get_ydata()) == [200.0, 230.0, 300.0, 500.0]
    assert list(by_label["true"].get_ydata()) == [950.0, 950.0]  # axhline at the true model's mean
    assert ax.get_xscale() == "linear"


def test_reward_axes_span_zero_to_a_thousand_even_when_every_reward_is_zero(tmp_path, monkeypatch):
    """An all-zero sweep (stoch-multistep on finger) is drawn on the 0-1000 scale, not matplotlib's +-0.05."""
    recs = [_rec("stoch-multistep", "finger-spin", f"stoch H={h}", "stoch", 0, 100, [0.0, 0.0], final=True, x=h)
            for h in (3, 5)]
    figs = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: figs.append(fig))
    figures.plot_sweep("stoch-multistep", recs, tmp_path / "s.png")
    figures.plot_curves("stoch-multistep", recs, tmp_path / "c.png")
    sweep_ax, (reward_ax, mse_ax) = figs[0].axes[0], figs[1].axes
    assert sweep_ax.get_ylim() == reward_ax.get_ylim() == figures.REWARD_YLIM
    assert mse_ax.get_ylim() != figures.REWARD_YLIM


def test_the_sources_figure_draws_the_pooled_mse_where_every_model_has_it(tmp_path, monkeypatch):
    """data-source: the MSE panel shows mse_pooled (one yardstick for every source) when every learned
    record of the task has it, else each model's own-split mse; bars per source, det beside stoch."""
    def rec(model, src, mse, pooled, sources=("mpc", "learner")):
        r = _rec("data-source", "walker-walk", f"{model} {src}", model, 0, 100, [100.0], final=True, mse=mse)
        extra = {} if pooled is None else {"mse_pooled": pooled, "mse_pooled_sources": list(sources)}
        return dict(r, data_source=src, x=src, **extra)
    figs = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: figs.append(fig))
    both = [rec("det", "mpc", 0.3, 0.9), rec("det", "learner", 0.5, 0.4)]
    figures.plot_sources("data-source", both, tmp_path / "a.png")
    figures.plot_sources("data-source", [both[0], rec("det", "learner", 0.5, None)], tmp_path / "b.png")
    other_pool = rec("det", "learner", 0.5, 0.4, sources=("mpc", "learner", "mpc-starts"))  # pooled over another set
    figures.plot_sources("data-source", [both[0], other_pool], tmp_path / "c.png")
    (pooled_ax, own_ax, mixed_ax) = (f.axes[1] for f in figs)
    assert [b.get_height() for b in pooled_ax.patches] == [0.9, 0.4] and "all sources" in pooled_ax.get_ylabel()
    assert [b.get_height() for b in own_ax.patches] == [0.3, 0.5] and "own test split" in own_ax.get_ylabel()
    assert [b.get_height() for b in mixed_ax.patches] == [0.3, 0.5]


def test_the_mse_by_observation_field(tmp_path):
    """Finger's 9 dims are position (4), velocity (3), touch (2): each field's mean over its dims and the
    seeds; records without mse_per_dim (older stores) are left out, and a store of only those gets none."""
    st = Store(tmp_path / "store")
    dims = [[1, 1, 1, 1, 2, 2, 2, 10, 20], [3, 1, 1, 1, 2, 2, 2, 10, 20]]
    for seed, d in enumerate(dims):
        st.write({**_rec("det-vs-stoch", "finger-spin", "det", "det", seed, 200, [500], final=True,
                         mse=float(np.mean(d))), "mse_per_dim": d})
    st.write(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 0, 200, [500], final=True))
    recs = list(st.records("det-vs-stoch"))
    assert report.mse_field_table("det-vs-stoch", recs).splitlines()[2] == \
        "| finger-spin | det | 4.56 | position (4) 1.25, velocity (3) 2, touch (2) 15 | 2 |"
    assert "cartpole-swingup" not in report.mse_field_table("det-vs-stoch", recs)
    assert "| finger-spin | det | 4.56 |" in report.report(st.root).read_text()
    assert report.mse_field_table("det-vs-stoch", [r for r in recs if r["task"] == "cartpole-swingup"]) == ""


def test_several_stores_are_reported_as_one(store, tmp_path, capsys):
    """A second store's cartpole seed 2 joins the first's; a job in both is taken from the first, and
    the index counts the shadowed records and those among them with other settings."""
    other = Store(tmp_path / "other")
    other.write(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 2, 200, [100, 100], final=True))
    other.write(_rec("det-vs-stoch", "cartpole-swingup", "true", "true", 0, None, [800, 820], final=True))
    other.write(dict(_rec("det-vs-stoch", "walker-walk", "det", "det", 0, 200, [1, 2], final=True), job_hash="x"))
    merged, shadowed, pooled = report.merged_records([store, other.root])
    assert shadowed == {store: (0, 0), other.root: (2, 1)} and pooled == []
    finals = [r for r in merged["det-vs-stoch"] if r["final"] and r["task"] == "cartpole-swingup"]
    assert sorted((r["model"], r["seed"]) for r in finals) == [
        ("det", 0), ("det", 1), ("det", 2), ("stoch", 0), ("stoch", 1), ("true", 0), ("true", 1)]
    out = tmp_path / "r"
    assert report.main([str(store), str(other.root), "--out", str(out)]) == 0
    text = (out / "index.md").read_text()
    assert text.startswith(f"# Ablation report: {store}, {other.root}\n\n2 records of {other.root} are shadowed "
                           "by the same job's in an earlier store (1 of them with other settings).")
    section = text.split("## det-vs-stoch (smoke scale)")[1].split("\n## ")[0]
    rows = {ln.split(" | ")[0][2:]: ln.rstrip(" |").split(" | ")[1:] for ln in section.splitlines()
            if ln.startswith("| ") and "seed" in ln}
    assert rows["det"][0].endswith(", 3 seeds") and rows["det"][1].endswith(", 2 seeds")  # cartpole, walker
    assert rows["det"][1].startswith("705.2 (")  # walker seed 0 from the first store, not the [1, 2] one
    assert rows["true"][0].endswith(", 2 seeds")  # the record in both stores counted once
    # the same store twice (once by another path) is one store
    assert report.merged_records(report._distinct_stores([store, store / ".." / store.name]))[1] == {store: (0, 0)}
    with pytest.raises(SystemExit) as e:
        report.main([str(store), str(tmp_path / "missing")])
    assert e.value.code == 2 and "is not an ablation store" in capsys.readouterr().err


def test_a_job_is_taken_whole_from_the_first_store_that_has_it(tmp_path):
    """A first store with only the 100-update snapshot of a job (a run cut short) keeps the whole job:
    the later store's 100 and 200 are both shadowed, so no curve joins two runs. The same seed under
    another job id (another --snapshot-every) is pooled, and named."""
    first, second = Store(tmp_path / "a"), Store(tmp_path / "b")
    first.write(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 0, 100, [500, 500], final=False))
    for u in (100, 200):
        second.write(dict(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 0, u, [600, 600], final=u == 200),
                          job_hash="other"))
    second.write(dict(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 0, 200, [700, 700], final=True),
                      job_id="smoke-cartpole-swingup-det-seed0-snap200"))
    merged, shadowed, pooled = report.merged_records([first.root, second.root])
    recs = merged["det-vs-stoch"]
    assert sorted((r["job_id"], r["updates"], r["episode_rewards"][0]) for r in recs) == [
        ("smoke-cartpole-swingup-det-seed0", 100, 500), ("smoke-cartpole-swingup-det-seed0-snap200", 200, 700)]
    assert shadowed == {first.root: (0, 0), second.root: (2, 2)}
    assert pooled == [f"det-vs-stoch smoke 'det' cartpole-swingup seed 0: smoke-cartpole-swingup-det-seed0 "
                      f"({first.root}), smoke-cartpole-swingup-det-seed0-snap200 ({second.root})"]
    text = report.report([first.root, second.root], tmp_path / "r").read_text()
    assert "Pooled from several stores under different job ids" in text and pooled[0] in text


# ------------------------------------------------------------------ published studies (results/, docs/results.md)

def test_a_study_folder_of_records_reports_as_its_store_does(store, tmp_path):
    """--export compacts a store's records into results/<study>/records.jsonl (a study.json to edit beside
    them); that folder is a report input like the store, with the same tables."""
    assert report.main([str(store), "--export", str(tmp_path / "study")]) == 0
    study = published.Study.load(tmp_path / "study")
    assert len(study.records) == 38 and all("settings" not in r for r in study.records)
    assert study.spec["figures"] == [{"kind": "curves"}, {"kind": "sweep"}, {"kind": "hist"}]
    hist = study.records[0]["reward_discrepancy_hist"]
    assert hist["edges"][:3] == pytest.approx([-1.0, -0.98, -0.96]) and len(hist["edges"]) == len(HIST_EDGES)
    from_store = report.report(store, tmp_path / "a").read_text().split("\n", 1)[1]
    from_study = report.report(tmp_path / "study", tmp_path / "b").read_text().split("\n", 1)[1]
    assert from_study == from_store
    assert (tmp_path / "b" / "det-vs-stoch-smoke-curves.png").stat().st_size > 5000


def test_publish_appends_a_new_study_keeps_the_prose_and_is_idempotent(store, tmp_path):
    results, docs = tmp_path / "results", tmp_path / "docs"
    published.export([store], results / "new-study")
    spec = json.loads((results / "new-study" / "study.json").read_text())
    spec.update(commands=["python -m warpmb.ablate det-vs-stoch --out runs/x"],
                tables=[{"kind": "headline", "experiment": "det-vs-stoch"}],
                figures=[{"kind": "bars", "experiment": "det-vs-stoch"}])
    (results / "new-study" / "study.json").write_text(json.dumps(spec))
    docs.mkdir()
    (docs / "results.md").write_text("# Results\n\nSome prose.\n")
    path = published.publish(results, docs)
    text = path.read_text()
    assert text.startswith("# Results\n\nSome prose.\n\n"
                           "## det-vs-stoch, replan-interval, reward-discrepancy, walker-transfer, ")
    assert "<!-- report: new-study -->\nMade on CPU: test, 2026-12-13 to 2026-12-15; records: " in text
    assert "```bash\npython -m warpmb.ablate det-vs-stoch --out runs/x\n```" in text
    assert "| cartpole-swingup | 810.0 | 705.2 | 505.2 |" in text  # true, det, stoch: the final models' means
    assert "![det-vs-stoch-smoke-bars](../results/new-study/det-vs-stoch-smoke-bars.png)" in text
    assert (results / "new-study" / "det-vs-stoch-smoke-bars.png").stat().st_size > 5000
    path.write_text(text.replace("Some prose.", "Other prose."))
    assert published.publish(results, docs).read_text() == text.replace("Some prose.", "Other prose.")


def test_publish_refuses_a_block_of_no_study_and_an_unknown_kind(store, tmp_path, capsys):
    results, docs = tmp_path / "results", tmp_path / "docs"
    published.export([store], results / "s")
    docs.mkdir()
    (docs / "results.md").write_text("<!-- report: gone -->\nold\n<!-- /report -->\n")
    with pytest.raises(SystemExit) as e:
        report.main(["--published", str(results), str(docs)])
    assert e.value.code == 2 and "gone: no such study" in capsys.readouterr().err
    (docs / "results.md").write_text("")
    (results / "s" / "study.json").write_text(json.dumps({"tables": [{"kind": "nope"}]}))
    with pytest.raises(published.PublishError, match="table kind 'nope'; known: models, headline"):
        published.publish(results, docs)
    with pytest.raises(SystemExit) as e:
        report.main(["--published", str(results), str(docs), str(store)])
    assert e.value.code == 2


def test_docs_results_md_is_what_the_published_records_give():
    """Every table of docs/results.md is regenerated from results/ (figures named, not drawn): the
    committed page is what `python -m warpmb.report --published results docs` writes."""
    text = (REPO / "docs" / "results.md").read_text()
    assert published.render(text, published.studies(REPO / "results"), REPO / "docs", draw=False) == text


def test_the_headline_figure_is_redrawn_from_its_records(tmp_path):
    """det-vs-stoch on one GPU (the paper's Fig. 2): its records give the published table's numbers and
    redraw its figure."""
    src = REPO / "results" / "det-vs-stoch_h200_2026-12-20"
    for name in ("study.json", "records.jsonl"):
        (tmp_path / name).write_bytes((src / name).read_bytes())
    study = published.Study.load(tmp_path)
    headline = published.table_headline(study.records, study).splitlines()
    assert headline[2:] == ["| cartpole-swingup | 855.3 | 836.6 | 853.2 |", "| finger-spin | 983.0 | 418.9 | 0.2 |",
                            "| walker-walk | 922.9 | 119.0 | 87.5 |"]
    (path,) = published.draw_figures(study)
    assert path.name == "det-vs-stoch-small-bars.png" and path.stat().st_size > 5000
    assert (src / path.name).is_file()  # the committed figure of the same name


def test_export_takes_the_stores_dataset_levels_and_a_study_figure_draws_them(store, tmp_path):
    """The levels of the datasets a store collected become rows of kind "level" (returns, coverage) that the
    levels table and the level_returns figure are drawn from."""
    meta = {"task": "cartpole-swingup", "levels": {str(lv): dict(
        task="cartpole-swingup", level=lv, n_episodes=2, max_steps=100, backend="mujoco-c",
        returns=[10.0 * lv, 20.0 * lv],
        return_min=10.0 * lv, return_mean=15.0 * lv, return_max=20.0 * lv, coverage={"return_mean": 15.0 * lv},
        device_name="CPU: test", date="2026-12-13") for lv in (0, 1)}}
    (store / "data" / "cartpole-swingup-smoke-seed0").mkdir(parents=True)
    (store / "data" / "cartpole-swingup-smoke-seed0" / "meta.json").write_text(json.dumps(meta))
    published.export([store], tmp_path / "s")
    spec = {"tables": [{"kind": "levels"}], "figures": [{"kind": "level_returns"}]}
    (tmp_path / "s" / "study.json").write_text(json.dumps(spec))
    study = published.Study.load(tmp_path / "s")
    rows = [r for r in study.records if r.get("kind") == "level"]
    assert [(r["level"], r["returns"], r["dataset"], r["coverage"]) for r in rows] == [
        (0, [0.0, 0.0], "cartpole-swingup-smoke-seed0", {"return_mean": 0.0}),
        (1, [10.0, 20.0], "cartpole-swingup-smoke-seed0", {"return_mean": 15.0})]
    assert published.table_levels(study.records, study).splitlines()[2] == \
        "| cartpole-swingup | 2 x 100 | 0.0 / 0.0 / 0.0 | 10.0 / 15.0 / 20.0 |"
    (path,) = published.draw_figures(study)
    assert path.name == "level_returns.png" and path.stat().st_size > 5000


def test_export_and_report_take_the_levels_of_data_read_from_outside_the_store(tmp_path, capsys):
    """A job trained with --data-root names its data folder (data_path): --export and the report's datasets
    section take that dataset's levels from there, and a named folder that is gone is left out with a note."""
    outside = tmp_path / "elsewhere" / "cartpole-swingup-smoke-seed0"
    outside.mkdir(parents=True)
    outside.joinpath("meta.json").write_text(json.dumps({"task": "cartpole-swingup", "levels": {"0": dict(
        task="cartpole-swingup", level=0, n_episodes=2, max_steps=100, returns=[1.0, 3.0], return_min=1.0,
        return_mean=2.0, return_max=3.0, device_name="CPU: test", date="2026-12-13")}}))
    st = Store(tmp_path / "store")
    st.write(dict(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 0, 200, [500], final=True),
                  data_path=str(outside)))
    st.write(dict(_rec("det-vs-stoch", "cartpole-swingup", "det", "det", 1, 200, [510], final=True),
                  data_path=str(tmp_path / "gone")))
    published.export([st.root], tmp_path / "s")
    assert "the training data " + str(tmp_path / "gone") in capsys.readouterr().err
    records = published.Study.load(tmp_path / "s").records
    assert [(r["dataset"], r["return_mean"]) for r in records if r.get("kind") == "level"] == [
        ("cartpole-swingup-smoke-seed0", 2.0)]
    assert all("data_path" not in r for r in records)  # a machine's path is not published
    text = report.report(st.root).read_text()
    assert "| cartpole-swingup | 0 | 2 x 100 | 1.0 / 2.0 / 3.0 |" in text.split("## Datasets")[1]


def test_a_study_with_dataset_levels_merges_with_a_store(store, tmp_path):
    """A published study's level rows are no job's records: exporting it together with another store
    (--export STORE results/OLD) keeps its jobs and its levels once each, and the report reads it."""
    meta = {"task": "cartpole-swingup", "levels": {"0": dict(
        task="cartpole-swingup", level=0, n_episodes=2, max_steps=100, returns=[1.0, 3.0],
        return_min=1.0, return_mean=2.0, return_max=3.0, device_name="CPU: test", date="2026-12-13")}}
    (store / "data" / "cartpole-swingup-smoke-seed0").mkdir(parents=True)
    (store / "data" / "cartpole-swingup-smoke-seed0" / "meta.json").write_text(json.dumps(meta))
    published.export([store], tmp_path / "old")
    other = tmp_path / "other"
    (other / "records").mkdir(parents=True)  # a store without records of its own, with one dataset
    (other / "data" / "cartpole-swingup-smoke-seed0-learner").mkdir(parents=True)
    meta["levels"]["0"].update(returns=[4.0, 6.0], return_min=4.0, return_mean=5.0, return_max=6.0)
    (other / "data" / "cartpole-swingup-smoke-seed0-learner" / "meta.json").write_text(json.dumps(meta))
    published.export([other, tmp_path / "old"], tmp_path / "new")
    old, new = (published.Study.load(tmp_path / n).records for n in ("old", "new"))
    jobs = [r for r in new if "kind" not in r]
    assert jobs == [r for r in old if "kind" not in r] and len(jobs) == 38
    assert [(r["dataset"], r["return_mean"]) for r in new if r.get("kind") == "level"] == [
        ("cartpole-swingup-smoke-seed0-learner", 5.0), ("cartpole-swingup-smoke-seed0", 2.0)]
    assert report.report(tmp_path / "new", tmp_path / "rep").is_file()
    published.export([store, tmp_path / "old"], tmp_path / "again")  # a store with its own export: levels once
    again = published.Study.load(tmp_path / "again").records
    assert [r["dataset"] for r in again if r.get("kind") == "level"] == ["cartpole-swingup-smoke-seed0"]
