"""python -m warpmb.render on stored cartpole episodes: the replay reproduces the stored observations, a
20-step episode gives the frames it should, two episodes tile, the report links a clip; usage errors exit
with code 2 and name what is allowed.

The pictures need a headless OpenGL (MUJOCO_GL=osmesa or egl, set up here in a fresh process: the test
process itself has MUJOCO_GL=disable); where neither loads those tests skip and say why.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import warpmb
from warpmb import evaluate, metrics, render, video

ROOT = Path(__file__).resolve().parents[1]
W, H = 96, 64  # small pictures: fast on a software renderer


@pytest.fixture(scope="module")
def episodes(tmp_path_factory) -> Path:
    """Two 20-step cartpole-swingup episodes planned with the true model (a tiny planner), as evaluate stores them."""
    out = tmp_path_factory.mktemp("render") / "ev"
    assert evaluate.main(["--task", "cartpole-swingup", "--model", "true", "--episodes", "2", "--max-steps", "20",
                          "--device", "cpu", "--backend", "mujoco-c", "--particles", "8", "--horizon", "0.1",
                          "--no-progress", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def gl() -> str:
    """A MUJOCO_GL backend that renders on this machine, else skip."""
    pytest.importorskip("imageio")
    problems = {}
    for backend in render.GL_BACKENDS:
        why = render.gl_problem(backend)
        if why is None:
            return backend
        problems[backend] = why
    pytest.skip("no headless OpenGL for MuJoCo's renderer: " + "; ".join(f"MUJOCO_GL={b}: {w}" for b, w in problems.items())
                + " (Debian/Ubuntu: apt-get install -y libosmesa6)")


def _render(gl: str, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=gl, WARP_CACHE_PATH=os.environ.get("WARP_CACHE_PATH", str(ROOT / ".warp_cache")),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "warpmb.render", *args], env=env, capture_output=True, text=True,
                          timeout=300)


def _frames(path: Path) -> np.ndarray:
    import imageio.v3 as iio
    return iio.imread(path, index=None)


def _picture(frames: np.ndarray, column: int) -> np.ndarray:
    """The 3D picture of tile ``column`` (first row) in every frame."""
    y, x = video.GAP + video._title_h(H), video.GAP + column * (W + video.GAP)
    return frames[:, y:y + H, x:x + W].astype(np.int64)


# ------------------------------------------------------------------------------------------ no GL needed
def test_the_replay_reproduces_the_stored_observations(episodes):
    ep = render.read_episode(episodes / "episode_1.npz")
    assert (ep.task, ep.label, ep.seed, ep.index, len(ep.actions)) == ("cartpole-swingup", "true", 0, 1, 20)
    frames, dev = render.replay(ep, 20)
    assert frames == [] and dev.shape == (21,)
    assert dev.max() <= render.TOLERANCE  # float64 observations, the same machine: exactly 0 in practice
    assert "max |replayed - stored| = 0 over 20 control steps (tolerance 1e-04)" in render.check_replay(ep, dev, 1e-4)
    ep.observations = ep.observations.copy()
    ep.observations[7, 2] += 1e-3  # as if stored by another machine
    _, dev = render.replay(ep, 20)
    with pytest.raises(render.ReplayMismatch, match=r"deviates from the stored observations by 0.001 \(tolerance 1e-04\), "
                                                    r"first beyond it at control step 7 of 20"):
        render.check_replay(ep, dev, 1e-4)


def test_the_predicted_reward_is_the_discrepancy_plus_the_observed(episodes):
    ep = render.read_episode(episodes / "episode_0.npz")
    # the true model plans with plan_dt == control_dt: one plan per step, predicting the reward then observed
    np.testing.assert_array_equal(ep.predicted_at, np.arange(20))
    np.testing.assert_allclose(ep.predicted, ep.rewards, atol=1e-6)
    # walker's stochastic model: plan_dt 0.025 s against control_dt 0.01 s, a plan every 0.02 s
    rewards = np.random.default_rng(0).uniform(size=30)
    planner = dict(plan_dt=0.025, replan_interval=0.02)
    steps = render.plan_steps(30, 0.01, 0.02)
    assert steps == list(range(0, 30, 2))
    truth = np.random.default_rng(1).uniform(size=len(steps))
    disc = metrics.reward_discrepancy([(k, truth[i:i + 1]) for i, k in enumerate(steps)], rewards[None], 0.025, 0.01)
    where, predicted = render.predicted_rewards(disc[:, 0], rewards, dict(planner=planner), 0.01)
    np.testing.assert_allclose(where, np.array(steps[:len(disc)]) + 1.5)  # 2.5 control steps ahead: reward index k + 1.5
    np.testing.assert_allclose(predicted, truth[:len(disc)])
    # with --true-prefix the learned model plans from step K on
    assert render.plan_steps(10, 0.01, 0.04, start=3) == [3, 7]


def test_the_model_label_comes_from_the_checkpoint(tmp_path):
    assert render.model_label("true") == "true"
    ckpt = tmp_path / "walker.pt"
    (tmp_path / "walker.pt.losses.json").write_text(json.dumps(dict(model_type="stoch")))
    assert render.model_label(str(tmp_path / "walker.u00000100.pt")) == "stoch"  # a snapshot: its run's
    assert render.model_label(str(ckpt)) == "stoch"
    assert render.model_label("runs/x/models/walker-walk-det-0123/model.pt") == "det"
    assert render.model_label("elsewhere/model.pt") == "model.pt"


def _usage_error(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as e:
        render.main(list(argv))
    assert e.value.code == 2
    return capsys.readouterr().err


def _episode_as(episodes: Path, folder: Path, task: str) -> Path:
    folder.mkdir()
    shutil.copy(episodes / "episode_0.npz", folder / "episode_0.npz")
    summary = json.loads((episodes / "summary.json").read_text())
    (folder / "summary.json").write_text(json.dumps(dict(summary, task=task)))
    return folder / "episode_0.npz"


def test_usage_errors_exit_2_naming_what_is_allowed(episodes, tmp_path, capsys):
    ep0, out = str(episodes / "episode_0.npz"), str(tmp_path / "v.gif")
    err = _usage_error(capsys, str(tmp_path / "episode_9.npz"), "--out", out)
    assert "episode_9.npz: no such episode file (give the DIR/episode_<i>.npz files that python -m warpmb.evaluate" in err
    err = _usage_error(capsys, ep0, "--out", out, "--camera", "top")
    assert "--camera 'top' is not a camera of cartpole-swingup; allowed: free, fixed, lookatcart" in err
    err = _usage_error(capsys, str(_episode_as(episodes, tmp_path / "w", "walker-walk")), "--out", out)
    assert "is not a walker-walk episode (the task of its summary.json): qpos0 has shape (2,), not (9,)" in err
    err = _usage_error(capsys, str(_episode_as(episodes, tmp_path / "b", "cartpole-balance")), "--out", out)
    assert "task 'cartpole-balance' is not known; known tasks: cartpole-swingup, " in err
    walker = tmp_path / "walker"  # a walker episode beside cartpole ones: one task per video
    walker.mkdir()
    wt = evaluate.get_task("walker-walk")
    np.savez(walker / "episode_0.npz", index=0, qpos0=np.zeros(wt.model.nq), qvel0=np.zeros(wt.model.nv),
             actions=np.zeros((3, wt.act_dim)), observations=np.zeros((4, wt.obs_dim)), rewards=np.zeros(3),
             control_dt=wt.control_dt)
    (walker / "summary.json").write_text(json.dumps(dict(task="walker-walk", model="true", seed=0)))
    err = _usage_error(capsys, ep0, str(walker / "episode_0.npz"), "--out", out)
    assert "is a walker-walk episode; one video shows one task, here cartpole-swingup" in err
    (tmp_path / "lone").mkdir()
    shutil.copy(ep0, tmp_path / "lone" / "episode_0.npz")
    assert "no readable summary.json beside it" in _usage_error(capsys, str(tmp_path / "lone" / "episode_0.npz"),
                                                                "--out", out)
    assert "--out v.avi: a video's name ends in .mp4 or .gif" in _usage_error(capsys, ep0, "--out", "v.avi")
    assert "--width 8 must be an integer in [16, 4096]" in _usage_error(capsys, ep0, "--out", out, "--width", "8")


def test_no_gl_backend_is_a_clear_error_naming_both(monkeypatch, episodes, tmp_path, capsys):
    monkeypatch.setattr(render, "gl_problem", lambda b: f"lib{b} not found")
    with pytest.raises(render.RenderError) as e:
        render.choose_gl(None)
    for text in ("MUJOCO_GL=egl: libegl not found", "MUJOCO_GL=osmesa: libosmesa not found",
                 "MUJOCO_GL=egl on a GPU machine", "MUJOCO_GL=osmesa on a CPU machine", "apt-get install -y libosmesa6"):
        assert text in str(e.value)
    with pytest.raises(render.RenderError, match="MUJOCO_GL=disable turns rendering off; set MUJOCO_GL=egl"):
        render.choose_gl("disable")
    # this test process imported mujoco with MUJOCO_GL=disable: a render here exits 2 and says so
    err = _usage_error(capsys, str(episodes / "episode_0.npz"), "--out", str(tmp_path / "v.gif"))
    assert "imported mujoco with MUJOCO_GL=disable" in err and "MUJOCO_GL=osmesa on a CPU machine" in err
    # evaluate --video checks before the episodes run
    monkeypatch.setattr(warpmb, "MUJOCO_GL_GIVEN", None)
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "cartpole-swingup", "--device", "cpu", "--out", str(tmp_path / "ev"),
                       "--video", str(tmp_path / "v.gif")])
    assert e.value.code == 2 and "no OpenGL backend for MuJoCo's offscreen renderer" in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()


def test_ci_installs_what_the_readme_says():
    line = "apt-get install -y libosmesa6"
    assert line in (ROOT / "README.md").read_text() and line in (ROOT / ".ci" / "run").read_text()


# ------------------------------------------------------------------------------------------ pictures
def test_a_20_step_episode_renders_its_frames(episodes, gl, tmp_path):
    out = tmp_path / "cartpole.gif"
    done = _render(gl, str(episodes / "episode_0.npz"), "--out", str(out), "--fps", "100", "--width", str(W),
                   "--height", str(H))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "max |replayed - stored| = 0 over 20 control steps (tolerance 1e-04)" in done.stderr
    assert f"21 frames of {video.frame_size(1, W, H)[1]}x{video.frame_size(1, W, H)[0]} at 100 fps" in done.stderr
    frames = _frames(out)
    assert frames.shape == (21, *video.frame_size(1, W, H), 3)  # the start state and one frame per control step
    pictures = _picture(frames, 0)
    assert pictures.std() > 10  # a scene, not a blank
    assert np.abs(np.diff(pictures, axis=0)).mean() > 0.1  # and it moves


def test_evaluate_renders_its_episodes_at_the_end(gl, tmp_path, monkeypatch, capfd):
    """evaluate --video: at the default 25 fps, a frame every 4 control steps (real time)."""
    monkeypatch.setattr(warpmb, "MUJOCO_GL_GIVEN", gl)  # (what the render process is given)
    capfd.readouterr()
    assert evaluate.main(["--task", "cartpole-swingup", "--episodes", "1", "--max-steps", "20", "--device", "cpu",
                          "--backend", "mujoco-c", "--particles", "8", "--horizon", "0.1", "--no-progress",
                          "--out", str(tmp_path / "ev"), "--video", str(tmp_path / "ev.gif")]) == 0
    assert "max |replayed - stored| = 0 over 20 control steps" in capfd.readouterr().err
    assert _frames(tmp_path / "ev.gif").shape == (6, *video.frame_size(1, 320, 240), 3)


def test_two_episodes_tile_side_by_side(episodes, gl, tmp_path, monkeypatch):
    jobs = [dict(episodes=[str(episodes / "episode_0.npz"), str(episodes / "episode_1.npz")], out=str(tmp_path / "two.mp4"),
                 fps=100, width=W, height=H, steps=10),
            dict(episodes=[str(tmp_path / "episode_7.npz")], out=str(tmp_path / "none.gif"))]
    monkeypatch.setattr(warpmb, "MUJOCO_GL_GIVEN", gl)  # (what the render process is given)
    results = render.run_jobs(jobs)
    assert results[0]["ok"] and results[0]["deviation"] == 0.0, results
    assert not results[1]["ok"] and "episode_7.npz: no such episode file" in results[1]["error"]
    frames = _frames(tmp_path / "two.mp4")
    h, w = video.frame_size(2, W, H)
    assert frames.shape == (11, h, w, 3) and w == 2 * W + 3 * video.GAP
    left, right = _picture(frames, 0), _picture(frames, 1)
    assert left.std() > 10 and right.std() > 10
    assert np.abs(left - right).mean() > 1  # two episodes from two start states


def test_the_report_links_a_clip_per_setting_and_task(episodes, gl, tmp_path, monkeypatch, capsys):
    from warpmb import report
    from warpmb.results import Store
    pytest.importorskip("matplotlib")
    st = Store(tmp_path / "store")
    st.write(dict(experiment="det-vs-stoch", job_id="smoke-cartpole-swingup-true-seed0", checkpoint="true", job_hash="h",
                  scale="smoke", task="cartpole-swingup", train_task="cartpole-swingup", setting="true", model="true",
                  x=None, seed=0, updates=None, final=True, status="ok", episode_rewards=[1.0, 2.0],
                  normalized_reward_mean=1.5, eval_dir=str(episodes), device_name="CPU: test", date="2026-12-22",
                  reward_discrepancy_hist=dict(edges=np.linspace(-1, 1, 101).tolist(), counts=[0] * 100, n_nonfinite=0)))
    monkeypatch.setattr(warpmb, "MUJOCO_GL_GIVEN", "disable")
    text = report.report(st.root).read_text()
    assert "Clips of the stored episodes: not drawn (MUJOCO_GL=disable turns rendering off" in text
    monkeypatch.setattr(warpmb, "MUJOCO_GL_GIVEN", gl)
    text = report.report(st.root).read_text()
    clip = st.root / "report" / "clips" / "det-vs-stoch-smoke-cartpole-swingup-true.gif"
    assert "- cartpole-swingup: [true](clips/det-vs-stoch-smoke-cartpole-swingup-true.gif)" in text
    frames = _frames(clip)
    assert frames.shape == (6, *video.frame_size(1, report.CLIP["width"], report.CLIP["height"]), 3)
    mtime = clip.stat().st_mtime_ns
    report.report(st.root)
    assert clip.stat().st_mtime_ns == mtime  # a clip newer than its episode is kept
