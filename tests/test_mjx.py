"""The MJX true model (``true/mjx``, optional: jax + mujoco-mjx) against C MuJoCo, and bench without it."""

import json
import sys
import types

import mujoco
import pytest
import torch

from warpmb import bench
from warpmb.backends import make_true_dynamics
from warpmb.tasks import get_task

from .helpers import advanced_env, random_actions, start_of

# float32 MJX (JAX's default) vs float64 C MuJoCo, absolute, in observation and reward units, over 4 plan
# steps of cartpole-swingup (RK4). Measured on a 2-core AMD EPYC (jax 0.10.2, mujoco-mjx 4.2.0): 2.4e-7
# (obs) and 0 (rewards); 9.5e-7 after 30 steps. By hand, same machine: finger-spin 2.9e-6 after 30 steps
# (touch and frame sensors), ball_in_cup 7.2e-7 and walker-walk 1.1e-4 (velocities) after 10.
MJX_ATOL = 1e-5


def test_mjx_matches_c_mujoco_on_cartpole():
    pytest.importorskip("jax", reason="needs jax and mujoco-mjx: pip install -e '.[peers]'")
    pytest.importorskip("mujoco.mjx", reason="needs mujoco-mjx: pip install -e '.[peers]'")
    from warpmb.backends import mjx
    if mjx.unavailable():
        pytest.skip(mjx.unavailable())
    task = get_task("cartpole-swingup")
    start = start_of(task, [advanced_env(task, seed=s) for s in (1, 2)])
    acts = random_actions(task, (2, 3, 4))  # B = 2, P = 3, T = 4
    ref = make_true_dynamics("mujoco-c", task, task.control_dt, "cpu", nthread=2).rollout(start, acts, need_obs=True)
    dyn = make_true_dynamics("mjx", task, task.control_dt, "cpu")
    out = dyn.rollout(start, acts, need_obs=True)
    assert out.obs.shape == (2, 3, 4, task.obs_dim) and out.rewards.shape == (2, 3, 4)
    assert out.obs.dtype == torch.float32 and dyn.precision == "fp32"
    torch.testing.assert_close(out.obs, ref.obs, rtol=0, atol=MJX_ATOL)
    torch.testing.assert_close(out.rewards, ref.rewards, rtol=0, atol=MJX_ATOL)
    again = dyn.rollout(start, acts)  # every world restarts from its start state (the same compiled function)
    torch.testing.assert_close(again.rewards, out.rewards, rtol=0, atol=0)
    assert again.obs is None
    assert task.model.opt.enableflags & 2  # MJX's copy lost cartpole's energy flag, the task's model did not
    if not torch.cuda.is_available():  # bench skips true/mjx on CUDA where jax has no GPU, naming the fix
        assert 'pip install "jax[cuda12]"' in mjx.unavailable("cuda")


def test_without_jax_bench_skips_mjx_and_the_backend_names_the_install(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "jax", None)  # import jax raises ImportError, installed or not
    with pytest.raises(ImportError, match=r'pip install -e "\.\[peers\]"'):
        make_true_dynamics("mjx", get_task("cartpole-swingup"), 0.01, "cpu")
    out = tmp_path / "b"
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "--repeats", "1",
                       "--particles", "4", "--impls", "true/mjx", "true/mujoco-c", "--threads", "1",
                       "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert 'warpmb bench: skipping true/mjx: jax is not importable (pip install -e ".[peers]")' in err
    data = json.loads((out / "bench.json").read_text())
    assert [r["impl"] for r in data["records"]] == ["true/mujoco-c"]
    assert "jax" not in data["versions"]
    from warpmb.backends import mjx
    monkeypatch.setitem(sys.modules, "jax", types.ModuleType("jax"))  # jax there, mujoco-mjx not
    monkeypatch.setitem(sys.modules, "mujoco.mjx", None)
    monkeypatch.delattr(mujoco, "mjx", raising=False)
    assert mjx.unavailable() == 'mujoco-mjx is not importable (pip install -e ".[peers]")'
    # --threads is recorded, and every record has its warm-up apart from its timing
    r = data["records"][0]
    assert data["threads"] == 1 and r["threads"] == 1 and r["warmup_s"] > 0 and r["warmup_steps"] == 2
    assert "| warm-up [s] |" in (out / "bench.md").read_text() and "true/mujoco-c threads: 1" in (
        out / "bench.md").read_text()


@pytest.mark.parametrize("argv,message", [
    (["--impls", "true/brax"], "--impls 'true/brax' is not known; allowed: true/mujoco-warp, true/mujoco-c, "
                               "true/mjx, learned/warp-graph"),
    (["--threads", "0"], "--threads [0] must be >= 1"),
])
def test_bench_refuses_unknown_implementations_and_thread_counts(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        bench.main(["--device", "cpu", *argv, "--out", str(tmp_path)])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_mjx_is_opt_in_and_planned_on_the_benchs_device():
    assert "true/mjx" in bench.IMPLS and "true/mjx" not in bench.default_impls(torch.device("cuda"))
    assert "true/mjx" in bench.ON_DEVICE_TRUE and "true/mujoco-c" not in bench.ON_DEVICE_TRUE
