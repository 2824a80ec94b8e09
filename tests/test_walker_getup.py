"""python -m warpmb.diagnose walker_getup on hand-made walker episodes: the fall, the step it stands again
(a run of HOLD steps above UP m), the reward from then on; the CLI reads stores and evaluation folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from warpmb.diagnose import walker_getup
from warpmb.results import Store


def _episode(path: Path, height: np.ndarray, rewards: np.ndarray) -> Path:
    obs = np.zeros((len(rewards) + 1, 25))  # the stored walker observation: 24 + horizontal velocity
    obs[:, 13] = 1.5  # an orientation beside the height: never read as the height
    obs[:-1, 14] = height
    obs[-1, 14] = height[-1]
    np.savez(path, observations=obs, rewards=rewards)
    return path


def test_getup_statistics(tmp_path):
    t = np.arange(1000)
    # falls to 0.2 m by step 40, stands from step 300 on (one dip above it breaks an earlier run)
    h = np.where(t < 40, 1.3 - t * 0.0275, 0.2)
    h = np.where((t >= 150) & (t < 230), 1.2, h)  # 80 steps up: shorter than HOLD, not standing
    h = np.where(t >= 300, 1.25, h)
    r = np.where(t >= 300, 0.9, 0.05)
    s = walker_getup.episode_stats(_episode(tmp_path / "a.npz", h, r))
    assert s["stood"] == 300 and abs(s["after"] - 900.0) < 1e-9 and abs(s["lowest"] - 0.2) < 1e-12
    assert abs(s["up"] - (8 + 80 + 700) / 1000) < 1e-12  # above 1.1 m: steps 0-7 of the fall, the dip, from 300
    assert abs(s["normalized"] - 1000 * (0.9 * 700 + 0.05 * 300) / 1000) < 1e-9
    assert abs(s["tail"] - 900.0) < 1e-9 and abs(s["tail_height"] - 1.25) < 1e-12
    never = walker_getup.episode_stats(_episode(tmp_path / "b.npz", np.full(1000, 0.37), np.full(1000, 0.04)))
    assert never["stood"] is None and np.isnan(never["after"]) and never["up"] == 0.0
    # a run of exactly HOLD steps above UP stands; HOLD - 1 does not
    for n, stood in ((walker_getup.HOLD, 50), (walker_getup.HOLD - 1, None)):
        h = np.where((t >= 50) & (t < 50 + n), 1.2, 0.3)
        assert walker_getup.episode_stats(_episode(tmp_path / "r.npz", h, np.zeros(1000)))["stood"] == stood
    # up from the first step: stands from step 0
    assert walker_getup.episode_stats(_episode(tmp_path / "c.npz", np.full(200, 1.3), np.ones(200)))["stood"] == 0


def test_cli_reads_stores_and_evaluation_folders(tmp_path, capsys):
    ev = tmp_path / "evals" / "e"
    ev.mkdir(parents=True)
    t = np.arange(400)
    _episode(ev / "episode_0.npz", np.where(t >= 200, 1.25, 0.3), np.where(t >= 200, 0.8, 0.0))
    _episode(ev / "episode_1.npz", np.full(400, 0.37), np.full(400, 0.04))
    rec = dict(experiment="x", task="walker-walk", final=True, eval_dir=str(ev), setting="det", seed=1,
               episode_rewards=[400.0, 40.0], job_id="j", checkpoint="u1", job_hash="h")
    store = Store(tmp_path / "store")
    store.write(rec)
    store.write(dict(rec, checkpoint="u0", final=False))
    store.write(dict(rec, experiment="f", task="finger-spin", job_id="f"))
    # the last 250 of 400 steps: 50 down, 200 up at 0.8
    expected = ["| x | walker-walk | det | 1 | 0 | 400.0 | 0.30 | 200 | 800 | 0.50 | 640 | 1.06 |",
                "| x | walker-walk | det | 1 | 1 | 40.0 | 0.37 | - | - | 0.00 | 40 | 0.37 |"]
    # a record whose evaluation folder is not on this machine is skipped, named on stderr
    store.write(dict(rec, job_id="gone", eval_dir=str(tmp_path / "elsewhere")))
    (ev / "episode_0.bak.npz").write_bytes(b"not an episode")  # ignored: not episode_<i>.npz
    assert walker_getup.main([str(tmp_path / "store")]) == 0
    cap = capsys.readouterr()
    out = cap.out.splitlines()
    assert out[2:] == expected and "skipped x/gone:" in cap.err and "lacks episode(s) 0, 1 of 2" in cap.err
    n_cells = expected[0].count("|") - 1
    assert out[0].count("|") - 1 == n_cells and out[1].count("---") == n_cells
    (ev / "summary.json").write_text(json.dumps(dict(task="walker-walk", seed=1, episodes=[{}, {}])))
    assert walker_getup.main(["--eval-dir", str(ev)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| evaluation | seed | episode |")
    assert out[0].count("|") == out[1].count("---") + 1 == out[2].count("|")
    assert out[2:] == [row.replace("| x | walker-walk | det | 1 |", f"| {ev} | 1 |") for row in expected]
    other = tmp_path / "finger"
    other.mkdir()
    (other / "summary.json").write_text(json.dumps(dict(task="finger-spin", episodes=[{}])))
    gap = tmp_path / "gap"  # episodes 0 and 2 of 2: episode 1 is missing
    gap.mkdir()
    for i in (0, 2):
        _episode(gap / f"episode_{i}.npz", np.full(400, 0.37), np.full(400, 0.04))
    (gap / "summary.json").write_text(json.dumps(dict(task="walker-run", episodes=[{}, {}])))
    nolist = tmp_path / "nolist"
    nolist.mkdir()
    (nolist / "summary.json").write_text(json.dumps(dict(task="walker-stand")))
    for argv, msg in ((["--eval-dir", str(other)], "'finger-spin', not one of walker-walk"),
                      (["--eval-dir", str(gap)], "missing for i = 1"), (["--eval-dir", str(nolist)], "no 'episodes' list"),
                      (["--eval-dir", str(tmp_path)], "no summary.json"),
                      ([str(tmp_path / "store"), "f"], "no final walker-walk / walker-stand / walker-run records with stored"),
                      ([str(tmp_path / "store"), "z"], "it has: f, x"), ([], "give a store")):
        with pytest.raises(SystemExit):
            walker_getup.main(argv)
        assert msg in capsys.readouterr().err
