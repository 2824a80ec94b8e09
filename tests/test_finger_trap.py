"""python -m warpmb.diagnose finger_trap on hand-made episodes: a finger held at its limit is trapped, one
that visits it briefly or keeps earning reward is not; one that earns nothing and touches nothing over
the tail is idle, trapped or not; the CLI reads a store's records."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from warpmb.diagnose import finger_trap
from warpmb.results import Store


def _episode(path: Path, proximal: np.ndarray, rewards: np.ndarray, distal: np.ndarray | None = None,
             touch: np.ndarray | None = None, sensor: int = 8) -> Path:
    obs = np.zeros((len(rewards) + 1, 9))
    obs[:-1, 6] = 3.0  # the hinge velocity, beside the touch sensors: never counted as a touch
    obs[:-1, 0] = proximal
    if distal is not None:
        obs[:-1, 1] = distal
    if touch is not None:
        obs[:-1, sensor] = touch  # one of the two touch sensors (observations 7, 8); the other stays 0
    np.savez(path, observations=obs, rewards=rewards)
    return path


def test_trap_statistics(tmp_path):
    t = np.arange(1000)
    held = _episode(tmp_path / "a.npz", np.where(t >= 400, 1.97, 0.5), np.where(t < 400, 0.8, 0.0))
    s = finger_trap.episode_stats(held)
    assert s["longest"] == 600 and abs(s["at_limit"] - 0.6) < 1e-12 and s["trapped"] and s["joint"] == "proximal"
    assert abs(s["normalized"] - 320.0) < 1e-9 and s["tail"] == 0.0
    assert s["touching"] == 0.0
    visits = _episode(tmp_path / "b.npz", np.where(t % 100 < 50, 1.95, 0.0), np.full(1000, 0.9),
                      touch=np.where(t % 4 == 0, np.log1p(2.0), 0.0), sensor=7)
    s = finger_trap.episode_stats(visits)
    assert s["longest"] == 50 and not s["trapped"] and abs(s["tail"] - 900.0) < 1e-9 and s["touching"] == 0.25
    # the distal joint at its lower limit (beta-NLL beta = 1 seed 2), then both joints for a while
    distal = _episode(tmp_path / "d.npz", np.where((t >= 500) & (t < 600), -1.95, 0.9), np.zeros(1000),
                      distal=np.where(t >= 100, -2.08, 0.0))
    s = finger_trap.episode_stats(distal)
    assert s["longest"] == 900 and abs(s["at_limit"] - 0.9) < 1e-12 and s["trapped"] and s["joint"] == "distal"
    both = _episode(tmp_path / "e.npz", np.full(1000, 1.97), np.zeros(1000), distal=np.full(1000, -1.95))
    assert finger_trap.episode_stats(both)["joint"] == "both"
    # proximal, then distal, 400 steps each in one run: equal shares; distal longer: distal
    handover = _episode(tmp_path / "g.npz", np.where(t < 400, 1.97, 0.0), np.zeros(1000),
                        distal=np.where((t >= 400) & (t < 800), -2.0, 0.0))
    s = finger_trap.episode_stats(handover)
    assert s["longest"] == 800 and s["joint"] == "both"
    later = _episode(tmp_path / "h.npz", np.where(t < 300, 1.97, 0.0), np.zeros(1000),
                     distal=np.where((t >= 300) & (t < 800), -2.0, 0.0))
    assert finger_trap.episode_stats(later)["joint"] == "distal"
    # the joint of the longest run, not the episode's: proximal 200 steps twice, distal 250 once
    runs = _episode(tmp_path / "i.npz", np.where((t < 200) | ((t >= 300) & (t < 500)), 1.97, 0.0), np.zeros(1000),
                    distal=np.where((t >= 600) & (t < 850), -2.0, 0.0))
    s = finger_trap.episode_stats(runs)
    assert s["longest"] == 250 and s["joint"] == "distal" and abs(s["at_limit"] - 0.65) < 1e-12
    # at the limit all the time but every 50th step, earning nothing: no run of 300, trapped by the tail
    flicker = _episode(tmp_path / "j.npz", np.where(t % 50 == 0, 0.0, 1.97), np.zeros(1000))
    s = finger_trap.episode_stats(flicker)
    assert s["longest"] == 49 and abs(s["tail_at_limit"] - 0.98) < 1e-12 and s["trapped"]
    # the same while earning, or less than 90% of the tail at the limit: not trapped
    assert not finger_trap.episode_stats(_episode(tmp_path / "k.npz", np.where(t % 50 == 0, 0.0, 1.97),
                                                  np.full(1000, 0.1)))["trapped"]
    sparse = finger_trap.episode_stats(_episode(tmp_path / "l.npz", np.where(t % 5 == 0, 0.0, 1.97), np.zeros(1000)))
    assert abs(sparse["tail_at_limit"] - 0.8) < 1e-12 and not sparse["trapped"]
    free = finger_trap.episode_stats(_episode(tmp_path / "f.npz", np.zeros(1000), np.zeros(1000)))
    assert free["longest"] == 0 and free["joint"] == "-" and not free["trapped"]
    # long at the limit but still earning (the tail is not zero): not trapped
    earning = _episode(tmp_path / "c.npz", np.full(1000, 1.95), np.full(1000, 0.5))
    stats = finger_trap.episode_stats(earning)
    assert stats["longest"] == 1000 and not stats["trapped"]
    # held at the lower limit from step 7 on (the stochastic ensembles' trap): trapped too
    lower = _episode(tmp_path / "d.npz", np.where(t >= 7, -1.97, 0.0), np.zeros(1000))
    s = finger_trap.episode_stats(lower)
    assert s["longest"] == 993 and s["trapped"] and s["idle"]
    # hovering just off the limit, touching nothing, earning nothing (stoch-multistep H = 5): idle, not
    # trapped; one touch in the tail, or a touch only before it, decides
    hover = np.where(t % 3 == 0, 1.93, 1.85)  # beyond the limit every third step, just off it between
    s = finger_trap.episode_stats(_episode(tmp_path / "m.npz", hover, np.zeros(1000)))
    assert not s["trapped"] and s["idle"] and s["touching"] == 0.0 and s["longest"] == 1
    assert abs(s["tail_at_limit"] - 84 / 250) < 1e-12
    assert not finger_trap.episode_stats(_episode(tmp_path / "n.npz", hover, np.zeros(1000),
                                                  touch=np.where(t == 900, 1.0, 0.0)))["idle"]
    assert finger_trap.episode_stats(_episode(tmp_path / "o.npz", hover, np.zeros(1000),
                                              touch=np.where(t < 700, 1.0, 0.0)))["idle"]
    assert finger_trap.episode_stats(held)["idle"] and not finger_trap.episode_stats(visits)["idle"]


def test_cli_reads_the_stores_final_finger_records(tmp_path, capsys):
    ev = tmp_path / "evals" / "e"
    ev.mkdir(parents=True)
    t = np.arange(1000)
    _episode(ev / "episode_0.npz", np.where(t >= 400, 1.97, 0.5), np.where(t < 400, 0.8, 0.0))
    _episode(ev / "episode_1.npz", np.zeros(1000), np.full(1000, 0.9), touch=np.where(t < 500, 1.0, 0.0))
    rec = dict(experiment="x", task="finger-spin", final=True, eval_dir=str(ev), setting="det", seed=0,
               episode_rewards=[320.0, 900.0])
    store = Store(tmp_path)
    store.write(dict(rec, job_id="job", checkpoint="u1", job_hash="h"))
    store.write(dict(rec, job_id="job", checkpoint="u0", job_hash="h", final=False))
    store.write(dict(rec, experiment="y", task="walker-walk", job_id="w", checkpoint="u1", job_hash="h"))
    expected = ["| x | det | 0 | 0 | 320.0 | 0.60 | 600 | proximal | 0 | 1.00 | 0.00 | yes | yes |",
                "| x | det | 0 | 1 | 900.0 | 0.00 | 0 | - | 900 | 0.00 | 0.50 | no | no |"]
    for argv in ([str(tmp_path)], [str(tmp_path), "x"]):
        assert finger_trap.main(argv) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[2:] == expected
    with pytest.raises(SystemExit):  # an experiment the store does not have, named with those it has
        finger_trap.main([str(tmp_path), "z"])
    assert "experiment(s) z not in" in (err := capsys.readouterr().err) and "it has: x, y" in err
    with pytest.raises(SystemExit):  # only walker records
        finger_trap.main([str(tmp_path), "y"])
    assert "no final finger-spin records with stored evaluation episodes" in capsys.readouterr().err


def test_cli_reads_evaluation_folders(tmp_path, capsys):
    ev = tmp_path / "eval"
    ev.mkdir()
    t = np.arange(1000)
    _episode(ev / "episode_0.npz", np.where(t >= 400, 1.97, 0.5), np.where(t < 400, 0.8, 0.0))
    (ev / "summary.json").write_text(json.dumps(dict(task="finger-spin", seed=3, episodes=[{}])))
    assert finger_trap.main(["--eval-dir", str(ev)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("| evaluation | seed | episode |") and out[1].count("---") == 12
    assert out[2:] == [f"| {ev} | 3 | 0 | 320.0 | 0.60 | 600 | proximal | 0 | 1.00 | 0.00 | yes | yes |"]
    # a folder without summary.json, another task, episodes not stored, a store beside folders: refused
    (tmp_path / "empty").mkdir()
    other = tmp_path / "walker"
    other.mkdir()
    (other / "summary.json").write_text(json.dumps(dict(task="walker-walk", episodes=[{}])))
    missing = tmp_path / "missing"
    missing.mkdir()
    (missing / "summary.json").write_text(json.dumps(dict(task="finger-spin", episodes=[{}, {}])))
    for argv, msg in ((["--eval-dir", str(tmp_path / "empty")], "no summary.json"),
                      (["--eval-dir", str(other)], "'walker-walk', not one of finger-spin"),
                      (["--eval-dir", str(missing)], "2 episodes in summary.json"),
                      ([str(tmp_path), "--eval-dir", str(ev)], "not both"), ([], "give a store")):
        with pytest.raises(SystemExit):
            finger_trap.main(argv)
        assert msg in capsys.readouterr().err
