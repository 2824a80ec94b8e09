"""Fault injection into the ablation runner (issue 41): a smoke-scale det-vs-stoch run killed with SIGKILL at
seeded random points, and a store with damaged files, each run again to the end, holds the records of one
uninterrupted run (compared field by field, timings, dates and the store's own path aside)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

N_KILLS = 5
"""Kill points (each its own store: killed once, then run to the end), WORKERS at a time."""
WORKERS = 3
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # the same arithmetic in every run
UNTIMED = ("timings", "date", "written_at")


def _cmd(out: Path) -> list[str]:
    return [sys.executable, "-m", "warpmb.ablate", "det-vs-stoch", "--tasks", "cartpole-swingup", "--seeds", "1",
            "--scale", "smoke", "--device", "cpu", "--no-progress", "--out", str(out)]


def _run_to_the_end(out: Path) -> None:
    r = subprocess.run(_cmd(out), capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]


def _records(root: Path, copied_from: Path | None = None) -> dict[str, dict]:
    """{path under records/: record without its timings}, the store's path (and that of the store it was
    copied from) written as STORE."""
    out = {}
    for p in sorted((root / "records").glob("*/*/*.json")):
        text = p.read_text().replace(str(root), "STORE")
        rec = json.loads(text if copied_from is None else text.replace(str(copied_from), "STORE"))
        out[str(p.relative_to(root))] = {k: v for k, v in rec.items() if k not in UNTIMED}
    return out


def _assert_same_records(got: Path, want: dict[str, dict], what: str, copied_from: Path | None = None) -> None:
    mine = _records(got, copied_from)
    assert sorted(mine) == sorted(want), what
    for name, rec in want.items():
        for field in sorted(set(rec) | set(mine[name])):
            assert mine[name].get(field) == rec.get(field), f"{what}: {name} field {field!r}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: its store, records and wall time."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    t0 = time.perf_counter()
    _run_to_the_end(out)
    return out, _records(out), time.perf_counter() - t0


def test_kill_9_at_random_points_then_a_rerun_gives_the_uninterrupted_records(reference, tmp_path):
    _, want, duration = reference
    assert len(want) == 5  # det and stoch at 15 and 30 updates, the true model
    kill_at = np.random.default_rng(41).uniform(0.05, 0.95, N_KILLS) * duration

    def killed_and_rerun(i: int) -> tuple[float, bool]:
        out = tmp_path / f"store{i}"
        proc = subprocess.Popen(_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)
        try:
            proc.wait(timeout=kill_at[i])
            finished = True  # (the run was faster this time)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            finished = False
        _run_to_the_end(out)
        _assert_same_records(out, want, f"killed at {kill_at[i]:.1f} s")
        return kill_at[i], finished

    with ThreadPoolExecutor(WORKERS) as pool:
        results = list(pool.map(killed_and_rerun, range(N_KILLS)))
    assert sum(not finished for _, finished in results) >= N_KILLS - 1, results


def test_damaged_models_records_and_episodes_are_made_again(reference, tmp_path):
    ref, want, _ = reference
    out = tmp_path / "store"
    shutil.copytree(ref, out)
    recs = out / "records" / "det-vs-stoch"
    det = next((out / "models").glob("cartpole-swingup-det-*"))
    stoch = next((out / "models").glob("cartpole-swingup-stoch-*"))
    true_record = recs / "smoke-cartpole-swingup-true-seed0" / "true.json"
    true_eval = Path(json.loads(true_record.read_text())["eval_dir"].replace(str(ref), str(out)))
    damaged = [det / "model.pt.u00000030.pt", recs / "smoke-cartpole-swingup-det-seed0" / "u00000030.json",
               stoch / "model.pt", recs / "smoke-cartpole-swingup-stoch-seed0" / "u00000030.json",
               true_record, true_eval / "episode_0.npz"]
    for f in damaged:
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
    r = subprocess.run(_cmd(out), capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0, r.stderr[-3000:]
    logs = r.stderr + "".join(p.read_text() for p in (out / "logs").glob("*/*.log"))
    for f in damaged:
        assert f"{f} is damaged" in logs, f
        assert f.with_name(f.name + ".damaged").exists(), f
    _assert_same_records(out, want, "damaged files", copied_from=ref)
