"""Replays stored evaluation episodes in C MuJoCo and renders them side by side, rewards under each.

    python -m warpmb.render runs/walker-true/episode_0.npz runs/walker-det/episode_0.npz --out w.gif

An episode file is one that ``python -m warpmb.evaluate --out DIR`` wrote (DIR/episode_<i>.npz, the
run's DIR/summary.json beside it). Each is replayed from its start state (qpos0, qvel0) in the task's
dm_control environment, its actions stepped as evaluate stepped them, and drawn with MuJoCo's
offscreen renderer; the replay must reproduce the stored observations (checked and printed; exit
code 1 beyond --tolerance). Above each picture: the model (true, det, stoch), seed, episode and
normalized reward; below it, the reward obtained at every control step (blue line) and the planner's
predicted reward for the step it executed (orange dots, one per plan: the stored reward discrepancy
plus the reward observed). The cursor is the frame's time; what lies ahead of it is dimmed.

Headless: MUJOCO_GL=egl on a GPU machine, MUJOCO_GL=osmesa on a CPU machine (Debian/Ubuntu: apt-get
install -y libosmesa6); with MUJOCO_GL unset, the first of the two that works. Writes .mp4 (imageio
with imageio-ffmpeg) or .gif (imageio with Pillow): pip install 'warpmb[render]'.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .video import MAX_COLUMNS, Tile, compose, write_video

GL_BACKENDS = ("egl", "osmesa")
"""The headless OpenGL backends tried, in order, when MUJOCO_GL is unset."""
GL_HINT = ("MUJOCO_GL=egl on a GPU machine (the GPU driver's libEGL) or MUJOCO_GL=osmesa on a CPU machine "
           "(Debian/Ubuntu: apt-get install -y libosmesa6)")
_GL_OFF = ("disable", "disabled", "off", "false", "0")
FORMATS = (".mp4", ".gif")
TOLERANCE = 1e-4
"""Default largest |replayed - stored| observation entry. evaluate stores float64 observations and C
MuJoCo is deterministic: the same machine and MuJoCo build replay exactly (0). Another CPU or build may
differ in the last bits, which contacts (walker, humanoid) can grow over a long episode: raise
--tolerance to render such an episode anyway (the deviation is printed)."""
EPISODE_KEYS = ("index", "qpos0", "qvel0", "actions", "observations", "rewards", "control_dt")
"""What an episode file must hold (docs/formats.md, evaluation)."""
_PROBE = ("import mujoco\n"
          "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
          "r = mujoco.Renderer(m, 8, 8)\n"
          "r.update_scene(mujoco.MjData(m))\n"
          "r.render()\n"
          "r.close()\n")


class RenderError(ValueError):
    """What to render, or how, cannot work (the command exits with code 2)."""


class ReplayMismatch(RuntimeError):
    """The replay does not reproduce the stored observations (the command exits with code 1)."""


# ------------------------------------------------------------------------------------------ GL backend
def gl_problem(backend: str) -> str | None:
    """None when MuJoCo's offscreen renderer works with MUJOCO_GL=``backend`` (tried in a fresh
    process: a process picks its backend once, when it imports mujoco), else the reason it does not."""
    env = dict(os.environ, MUJOCO_GL=backend)
    env.pop("PYOPENGL_PLATFORM", None)
    if backend in GL_BACKENDS:
        env["PYOPENGL_PLATFORM"] = backend
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "no picture after 120 s"
    if done.returncode == 0:
        return None
    lines = [line.strip() for line in done.stderr.splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


def gl_off(given: str | None) -> str | None:
    """Why MUJOCO_GL=``given`` renders nothing (disable, off, ...), else None (nothing is tried)."""
    given = (given or "").strip().lower()
    return f"MUJOCO_GL={given} turns rendering off; set {GL_HINT}" if given in _GL_OFF else None


def choose_gl(given: str | None) -> str:
    """The MUJOCO_GL backend to render with: ``given`` (MUJOCO_GL as the user set it) if it works, else,
    when unset, the first of GL_BACKENDS that does. Raises RenderError naming both."""
    if gl_off(given):
        raise RenderError(gl_off(given))
    given = (given or "").strip().lower()
    errors = []
    for backend in [given] if given else GL_BACKENDS:
        why = gl_problem(backend)
        if why is None:
            return backend
        errors.append(f"MUJOCO_GL={backend}: {why}")
    raise RenderError(f"no OpenGL backend for MuJoCo's offscreen renderer ({'; '.join(errors)}); use {GL_HINT}")


def _user_gl() -> str | None:
    import warpmb
    return warpmb.MUJOCO_GL_GIVEN


def _prepare_gl() -> tuple[str | None, str | None]:
    """Sets this process's MUJOCO_GL before mujoco is imported; returns (backend, why rendering cannot work here)."""
    if "mujoco" in sys.modules:  # imported already (a call from Python): its choice stands
        current = os.environ.get("MUJOCO_GL", "")
        if current.strip().lower() in _GL_OFF:
            return None, (f"this process imported mujoco with MUJOCO_GL={current}; render in a fresh process "
                          f"(python -m warpmb.render, or warpmb.render.run) with {GL_HINT}")
        return current or None, None
    try:
        backend = choose_gl(_user_gl())
    except RenderError as e:
        return None, str(e)
    os.environ["MUJOCO_GL"] = backend
    if backend in GL_BACKENDS:
        os.environ["PYOPENGL_PLATFORM"] = backend
    return backend, None


def check_output(path: Path | str) -> None:
    """Raises RenderError unless ``path`` names a video this machine can write (.mp4 or .gif)."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise RenderError(f"--out {path}: a video's name ends in {' or '.join(FORMATS)}")
    need = ["imageio"] + (["imageio_ffmpeg"] if suffix == ".mp4" else [])
    missing = [m.replace("_", "-") for m in need if importlib.util.find_spec(m) is None]
    if missing:
        raise RenderError(f"writing {suffix} needs {' and '.join(missing)}: pip install 'warpmb[render]'")


def check_ready(path: Path | str) -> str:
    """For a command that renders at its end (evaluate --video): raises RenderError before the work
    when ``path`` cannot be written or no GL backend works here; returns the backend."""
    check_output(path)
    return choose_gl(_user_gl())


def subprocess_env() -> dict[str, str]:
    """This process's environment with MUJOCO_GL as the user set it (warpmb sets 'disable' for itself)."""
    env = dict(os.environ)
    given = _user_gl()
    if given is None:
        env.pop("MUJOCO_GL", None)
    else:
        env["MUJOCO_GL"] = given
    return env


def run(episodes: Sequence[Path | str], out: Path | str, *args: str) -> int:
    """``python -m warpmb.render EPISODES --out OUT ARGS`` in a fresh process (which picks its GL backend
    itself); returns its exit code. What it prints goes to this process's stdout and stderr."""
    cmd = [sys.executable, "-m", "warpmb.render", *map(str, episodes), "--out", str(out), *args]
    return subprocess.run(cmd, env=subprocess_env()).returncode


def run_jobs(jobs: list[dict]) -> list[dict]:
    """Renders several videos in one fresh process (``--jobs``): ``jobs`` as in ``--jobs``; returns one
    result per job: ``out``, ``ok``, ``error`` (None when ok), ``deviation``."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "jobs.json"
        path.write_text(json.dumps(jobs, default=str))
        done = subprocess.run([sys.executable, "-m", "warpmb.render", "--jobs", str(path)], env=subprocess_env(),
                              capture_output=True, text=True)
    results = {}
    for line in done.stdout.splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict) and "out" in r:
            results[str(r["out"])] = r
    err = [line for line in done.stderr.splitlines() if line.strip()]
    why = err[-1] if err else f"exit code {done.returncode}"
    return [results.get(str(j["out"]), dict(out=str(j["out"]), ok=False, error=why, deviation=None)) for j in jobs]


# ------------------------------------------------------------------------------------------ episodes
@dataclasses.dataclass
class StoredEpisode:
    """One stored evaluation episode. Arrays: qpos0 (nq,), qvel0 (nv,), actions (K, act_dim),
    observations (K + 1, obs_dim), rewards (K,) (rewards[j] after actions[j]); predicted_at (n,) the
    (fractional) index into rewards of each plan's predicted reward, predicted (n,) those predictions."""

    path: Path
    task: str
    label: str
    seed: int
    index: int
    qpos0: np.ndarray
    qvel0: np.ndarray
    actions: np.ndarray
    observations: np.ndarray
    rewards: np.ndarray
    control_dt: float
    predicted_at: np.ndarray
    predicted: np.ndarray

    @property
    def normalized_reward(self) -> float:
        return float(1000.0 * self.rewards.sum() / len(self.rewards))

    @property
    def title(self) -> str:
        return f"{self.label} · seed {self.seed} · episode {self.index}"


def model_label(model: str) -> str:
    """'true', or a checkpoint's model type (det, stoch) from its CKPT.losses.json or its path, else its name."""
    if model == "true":
        return "true"
    path = Path(model)
    run_ckpt = path.with_name(re.sub(r"\.u\d{8}(\.pt)$", r"\1", path.name))  # a snapshot's run
    try:
        return str(json.loads(run_ckpt.with_name(run_ckpt.name + ".losses.json").read_text())["model_type"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for part in reversed(path.parts):
        m = re.search(r"(?:^|[-_.])(det|stoch)(?:[-_.]|$)", part)
        if m:
            return m.group(1)
    return path.name


def plan_steps(n_steps: int, control_dt: float, replan_interval: float, start: int = 0) -> list[int]:
    """The control steps at which evaluate's agent planned (warpmb.agent.MPCAgent.act's schedule; with
    --true-prefix the learned model's first plan is at ``start``)."""
    from .agent import _EPS
    steps, since = [], None
    for k in range(start, n_steps):
        if since is None or since >= replan_interval - _EPS:
            steps.append(k)
            since = 0.0
        since += control_dt
    return steps


def predicted_rewards(discrepancy: np.ndarray, rewards: np.ndarray, summary: dict,
                      control_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(where, predicted): the planner's predicted reward of each plan, discrepancy + observed (the
    observed reward interpolated as warpmb.metrics.reward_discrepancy does), at the fractional reward
    index it refers to; empty where the summary lacks the planner or the plans do not match."""
    from .metrics import reward_discrepancy
    planner = summary.get("planner") or {}
    empty = np.zeros(0), np.zeros(0)
    if not discrepancy.size or "plan_dt" not in planner or "replan_interval" not in planner:
        return empty
    plan_dt = float(planner["plan_dt"])
    steps = plan_steps(len(rewards), control_dt, float(planner["replan_interval"]),
                       int(summary.get("true_prefix") or 0))
    observed = -reward_discrepancy([(k, np.zeros(1)) for k in steps], rewards[None, :].astype(np.float64), plan_dt,
                                   control_dt)[:, 0]
    if len(observed) != len(discrepancy):
        return empty
    where = np.asarray(steps[:len(observed)], dtype=np.float64) + max(0.0, plan_dt / control_dt - 1.0)
    return where, np.asarray(discrepancy, dtype=np.float64) + observed


def read_episode(path: Path | str) -> StoredEpisode:
    """An episode file of ``python -m warpmb.evaluate --out DIR`` with what its DIR/summary.json says of it.

    Raises RenderError naming what is wrong: no such file, not an episode, no summary.json, an unknown
    task, arrays that do not fit the summary's task."""
    from .tasks import TASK_NAMES, get_task
    path = Path(path)
    if not path.is_file():
        raise RenderError(f"{path}: no such episode file (give the DIR/episode_<i>.npz files that "
                          "python -m warpmb.evaluate --out DIR writes)")
    try:
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise RenderError(f"{path}: not an episode file ({e})") from e
    missing = [k for k in EPISODE_KEYS if k not in arrays]
    if missing:
        raise RenderError(f"{path}: not an evaluation episode: it lacks {', '.join(missing)} (an episode file "
                          f"holds {', '.join(EPISODE_KEYS)})")
    summary_path = path.parent / "summary.json"
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as e:
        raise RenderError(f"{path}: no readable summary.json beside it (evaluate writes the task, model and seed "
                          f"there): {e}") from e
    name = summary.get("task")
    if name not in TASK_NAMES:
        raise RenderError(f"{summary_path}: task {name!r} is not known; known tasks: {', '.join(TASK_NAMES)}")
    task = get_task(name)
    k = len(arrays["actions"])
    expect = dict(qpos0=(task.model.nq,), qvel0=(task.model.nv,), actions=(k, task.act_dim),
                  observations=(k + 1, task.obs_dim), rewards=(k,))
    bad = [f"{key} has shape {arrays[key].shape}, not {shape}" for key, shape in expect.items()
           if arrays[key].shape != shape]
    if abs(float(arrays["control_dt"]) - task.control_dt) > 1e-9:
        bad.append(f"control_dt is {float(arrays['control_dt'])} s, not {task.control_dt} s")
    if bad or k == 0:
        raise RenderError(f"{path} is not a {name} episode (the task of its summary.json): "
                          + ("; ".join(bad) or "it has no steps"))
    where, predicted = predicted_rewards(np.asarray(arrays.get("reward_discrepancy", np.zeros(0))),
                                         arrays["rewards"], summary, task.control_dt)
    return StoredEpisode(path, name, model_label(str(summary.get("model", "?"))), int(summary.get("seed", 0)),
                         int(arrays["index"]), arrays["qpos0"], arrays["qvel0"], arrays["actions"],
                         arrays["observations"], arrays["rewards"], task.control_dt, where, predicted)


def camera_names(task) -> tuple[str, ...]:
    """The task model's cameras, by name (or number where unnamed)."""
    m = task.model
    return tuple(m.camera(i).name or str(i) for i in range(m.ncam))


def camera_id(task, name: str | None) -> int:
    """MuJoCo's camera id of ``name`` ('free': -1; None: the model's first camera, else the free one)."""
    names = camera_names(task)
    if name is None:
        return 0 if names else -1
    if name == "free":
        return -1
    if name in names:
        return names.index(name)
    raise RenderError(f"--camera {name!r} is not a camera of {task.name}; allowed: {', '.join(('free', *names))}")


# ------------------------------------------------------------------------------------------ replay
class Pictures:
    """MuJoCo's offscreen renderer for one episode: ``pictures(physics)`` is the (height, width, 3) uint8
    picture of a dm_control physics' state from ``camera``. Close it (or use it in a ``with``)."""

    def __init__(self, width: int, height: int, camera: int):
        self.width, self.height, self.camera = width, height, camera
        self._renderer = None

    def __call__(self, physics) -> np.ndarray:
        if self._renderer is None:
            import mujoco
            model = physics.model.ptr
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
            model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
            try:
                self._renderer = mujoco.Renderer(model, self.height, self.width)
            except Exception as e:  # (no GL context: mujoco raises several kinds)
                raise RenderError(f"MuJoCo's offscreen renderer does not start "
                                  f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {e}; use {GL_HINT}") from e
        self._renderer.update_scene(physics.data.ptr, camera=self.camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "Pictures":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def replay(ep: StoredEpisode, n_steps: int, stride: int = 1,
           picture=None) -> tuple[list[np.ndarray], np.ndarray]:
    """Replays the first ``n_steps`` control steps of ``ep`` in C MuJoCo: the task's dm_control
    environment reset as evaluate reset it, set to (qpos0, qvel0), each action applied as
    warpmb.episodes.step_physics applies it.

    Returns:
      frames: ``picture(physics)`` of the states 0, stride, 2 stride, ... <= n_steps (none without ``picture``).
      deviation: (n_steps + 1,) the largest |replayed - stored| observation entry of each state.
    """
    from .episodes import step_physics
    from .evaluate import episode_seed
    from .tasks import get_task
    task = get_task(ep.task)
    env = task.make_env(episode_seed(ep.seed, ep.index))  # the task's own random state as evaluate had it
    env.reset()
    phys = env.physics
    phys.data.qpos[:] = ep.qpos0
    phys.data.qvel[:] = ep.qvel0
    phys.forward()
    n_sub = task.substeps(task.control_dt, "control_dt")
    dm_sub = round(env.control_timestep() / task.physics_dt)
    deviation = np.zeros(n_steps + 1)
    deviation[0] = np.max(np.abs(task.observe_physics(env) - ep.observations[0]))
    frames, physics_steps = [], 0
    for k in range(n_steps + 1):
        if picture is not None and k % stride == 0:
            frames.append(picture(phys))
        if k == n_steps:
            break
        physics_steps, _ = step_physics(env, ep.actions[k], n_sub, dm_sub, physics_steps, task)
        deviation[k + 1] = np.max(np.abs(task.observe_physics(env) - ep.observations[k + 1]))
    return frames, deviation


def check_replay(ep: StoredEpisode, deviation: np.ndarray, tolerance: float) -> str:
    """The line that says how well the replay reproduced the stored observations; raises ReplayMismatch
    when it deviates beyond ``tolerance`` (or is not finite)."""
    n = len(deviation) - 1
    k = int(np.argmax(np.where(np.isfinite(deviation), deviation, np.inf)))
    where = f"{ep.path} ({ep.task}, {ep.title})"
    bad = ~(deviation <= tolerance)
    if bad.any():
        raise ReplayMismatch(f"{where}: the replay deviates from the stored observations by {deviation[k]:.3g} "
                             f"(tolerance {tolerance:.0e}), first beyond it at control step {int(np.argmax(bad))} "
                             f"of {n}, most at {k}: recorded with another MuJoCo build or machine? "
                             "(--tolerance accepts it)")
    return (f"{where}: the replay reproduces the stored observations: max |replayed - stored| = "
            f"{deviation[k]:.2g} over {n} control steps (tolerance {tolerance:.0e})")


# ------------------------------------------------------------------------------------------ drawing
# ------------------------------------------------------------------------------------------ the command
@dataclasses.dataclass
class Options:
    """How a video is drawn (the command line's options)."""

    fps: float = 25.0
    """Frames per second; one frame every round(1 / (fps * control_dt)) control steps (about real time)."""
    width: int = 320
    """Of each episode's picture [px]."""
    height: int = 240
    """Of each episode's picture [px]."""
    camera: str | None = None
    """A camera of the task's model or 'free' (None: the model's first camera)."""
    steps: int | None = None
    """Render the first ``steps`` control steps (None: whole episodes)."""
    tolerance: float = TOLERANCE
    """Largest |replayed - stored| observation entry accepted."""

    def validate(self) -> None:
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise RenderError(f"--fps {self.fps} must be a number > 0")
        for name, lo in (("width", 16), ("height", 16)):
            v = getattr(self, name)
            if not isinstance(v, int) or not lo <= v <= 4096:
                raise RenderError(f"--{name} {v} must be an integer in [{lo}, 4096]")
        if self.steps is not None and (not isinstance(self.steps, int) or self.steps < 1):
            raise RenderError(f"--steps {self.steps} must be an integer >= 1")
        if not (self.tolerance >= 0):
            raise RenderError(f"--tolerance {self.tolerance} must be >= 0")


def prepare(paths: Sequence[Path | str], opt: Options) -> tuple[list[StoredEpisode], int]:
    """The episodes (one task) and the camera id; raises RenderError naming what is wrong."""
    from .tasks import get_task
    if not paths:
        raise RenderError("give at least one EPISODE.npz (python -m warpmb.evaluate --out DIR writes "
                          "DIR/episode_<i>.npz)")
    eps = [read_episode(p) for p in paths]
    for ep in eps[1:]:
        if ep.task != eps[0].task:
            raise RenderError(f"{ep.path} is a {ep.task} episode; one video shows one task, here {eps[0].task} "
                              f"(that of {eps[0].path})")
    return eps, camera_id(get_task(eps[0].task), opt.camera)


def render(eps: list[StoredEpisode], camera: int, out: Path, opt: Options, log=sys.stderr) -> dict:
    """Replays and renders ``eps`` into the video ``out``; returns what it did (frames, size, deviation).
    Raises ReplayMismatch (writing nothing) when a replay deviates beyond ``opt.tolerance``."""
    t0 = time.perf_counter()
    dt = eps[0].control_dt
    if len(eps) > 1:
        one = all(np.array_equal(e.qpos0, eps[0].qpos0) and np.array_equal(e.qvel0, eps[0].qvel0) for e in eps)
        print(f"warpmb.render: the {len(eps)} episodes start from {'one state' if one else 'different states'}",
              file=log)
    stride = max(1, round(1.0 / (opt.fps * dt)))
    tiles, worst = [], 0.0
    for ep in eps:
        n = min(opt.steps or len(ep.actions), len(ep.actions))
        with Pictures(opt.width, opt.height, camera) as pictures:
            frames, dev = replay(ep, n, stride, pictures)
        print(f"warpmb.render: {check_replay(ep, dev, opt.tolerance)}", file=log)
        worst = max(worst, float(dev.max()))
        tiles.append(Tile(ep, frames, n, opt.width, opt.height))
    n_frames = max(len(t.frames) for t in tiles)
    frames = compose(tiles, n_frames, stride)
    write_video(frames, out, opt.fps)
    speed = opt.fps * stride * dt
    if Path(out).suffix.lower() == ".gif" and opt.fps > 50:
        print(f"warpmb.render: note: browsers hold GIF frames shorter than 20 ms longer ({opt.fps:g} fps: "
              f"{1000 / opt.fps:.0f} ms); --fps 50 or less plays at the speed stated", file=log)
    info = dict(out=str(out), frames=n_frames, height=frames[0].shape[0], width=frames[0].shape[1], stride=stride,
                deviation=worst, seconds=time.perf_counter() - t0)
    print(f"warpmb.render: wrote {out}: {n_frames} frames of {info['width']}x{info['height']} at {opt.fps:g} fps "
          f"(a frame every {stride} control steps: {speed:.2g}x real time), MUJOCO_GL={os.environ.get('MUJOCO_GL')}, "
          f"{info['seconds']:.1f} s", file=log)
    return info


def _jobs(path: Path, defaults: Options) -> list[tuple[list[Path], Path, Options]]:
    try:
        raw = json.loads(Path(path).read_text())
        jobs = [([Path(p) for p in j["episodes"]], Path(j["out"]),
                 dataclasses.replace(defaults, **{k: v for k, v in j.items() if k not in ("episodes", "out")}))
                for j in raw]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise RenderError(f"--jobs {path}: not a JSON list of {{\"episodes\": [...], \"out\": ..., and options}}: {e}")
    for _, out, opt in jobs:
        check_output(out)
        opt.validate()
    return jobs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("episodes", nargs="*", type=Path, metavar="EPISODE.npz",
                   help="episode files of python -m warpmb.evaluate --out DIR (DIR/episode_<i>.npz), one task, tiled "
                        f"in the order given ({MAX_COLUMNS} to a row)")
    p.add_argument("--out", type=Path, default=None, help="the video to write: FILE.mp4 or FILE.gif")
    p.add_argument("--fps", type=float, default=Options.fps,
                   help="frames per second (default 25): a frame every round(1 / (fps * control_dt)) control steps, "
                        "about real time")
    p.add_argument("--width", type=int, default=Options.width, help="of each episode's picture [px] (default 320)")
    p.add_argument("--height", type=int, default=Options.height, help="of each episode's picture [px] (default 240)")
    p.add_argument("--camera", default=None, metavar="NAME",
                   help="a camera of the task's model, or 'free' (default: the model's first camera)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="render the first N control steps (default: whole episodes)")
    p.add_argument("--tolerance", type=float, default=TOLERANCE,
                   help="largest |replayed - stored| observation entry accepted (default 1e-4; the same machine and "
                        "MuJoCo replay exactly)")
    p.add_argument("--jobs", type=Path, default=None, metavar="FILE.json",
                   help="instead: several videos in one process, from a JSON list of {\"episodes\": [...], \"out\": "
                        "..., and any of fps, width, height, camera, steps, tolerance}; prints a JSON line per video "
                        "(python -m warpmb.report's clips)")
    args = p.parse_args(argv)
    defaults = Options(args.fps, args.width, args.height, args.camera, args.steps, args.tolerance)
    try:
        if args.jobs is not None:
            if args.episodes or args.out:
                raise RenderError("--jobs takes no EPISODE.npz or --out")
            jobs = _jobs(args.jobs, defaults)
        else:
            if args.out is None:
                raise RenderError("--out FILE.mp4|FILE.gif is required")
            check_output(args.out)
            defaults.validate()
            jobs = [(args.episodes, args.out, defaults)]
    except RenderError as e:
        p.error(str(e))
    _, gl_error = _prepare_gl()  # (before anything imports mujoco)
    if args.jobs is None:
        try:
            eps, camera = prepare(args.episodes, defaults)
            if gl_error:
                raise RenderError(gl_error)
        except RenderError as e:
            p.error(str(e))
        try:
            render(eps, camera, args.out, defaults)
        except ReplayMismatch as e:
            print(f"warpmb.render: {e}", file=sys.stderr)
            return 1
        except RenderError as e:
            p.error(str(e))
        return 0
    code = 0
    for paths, out, opt in jobs:
        result = dict(out=str(out), ok=False, error=gl_error, deviation=None)
        if not gl_error:
            try:
                result.update(ok=True, **render(*prepare(paths, opt), out, opt))
            except (RenderError, ReplayMismatch) as e:
                result.update(ok=False, error=str(e))
        code = code or (0 if result["ok"] else 2 if gl_error else 1)
        print(json.dumps(result), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
