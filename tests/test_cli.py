"""Entry points with tiny budgets: evaluate (incl. resume and usage errors), bench, device choice."""

import json

import numpy as np
import pytest
import torch

from warpmb import bench, evaluate, metrics
from warpmb.devices import resolve_device

TINY = ["--particles", "8", "--horizon", "0.1", "--no-progress"]


def test_evaluate_writes_summary_and_episodes_and_resumes(tmp_path, capsys):
    out = tmp_path / "ev"
    args = ["--task", "cartpole-swingup", "--model", "true", "--episodes", "3", "--envs", "2", "--max-steps", "6",
            "--seed", "3", "--device", "cpu", "--backend", "mujoco-c", "--out", str(out), *TINY]
    assert evaluate.main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert [e["index"] for e in s["episodes"]] == [0, 1, 2]
    assert s["device"] == "cpu" and s["backend"] == "mujoco-c" and s["planner"]["n_particles"] == 8
    assert s["wall_time_s"] > 0 and "mujoco" in s["versions"]
    # with the true model and plan_dt == control_dt the planner's predicted first-step reward is the
    # reward then observed (float32 observations against float64 ones)
    assert s["reward_discrepancy_abs_mean"] < 1e-5 and s["n_diverged"] == 0
    assert s["horizon_reward_discrepancy_mean"] is None  # no plan's 0.1 s horizon ends inside 6 steps
    with np.load(out / "episode_1.npz") as z:
        assert z["actions"].shape == (6, 1) and z["observations"].shape == (7, 5) and z["rewards"].shape == (6,)
        assert float(z["control_dt"]) == 0.01 and z["qpos0"].shape == (2,) and z["qvel0"].shape == (2,)
        np.testing.assert_allclose(s["episodes"][1]["normalized_reward"], 1000 * z["rewards"].mean())
        np.testing.assert_allclose(s["episodes"][1]["dmc_return"], z["dmc_rewards"].sum())
        # the recorded initial state is dm_control's reset for this seed and episode
        env = evaluate.get_task("cartpole-swingup").make_env(evaluate.episode_seed(3, 1))
        env.reset()
        np.testing.assert_array_equal(z["qpos0"], env.physics.data.qpos)
    capsys.readouterr()
    (out / "episode_2.npz").unlink()  # as if killed before the last batch was written
    mtime = (out / "episode_0.npz").stat().st_mtime_ns
    assert evaluate.main(args) == 0
    assert "resuming: 2 of 3 episodes" in capsys.readouterr().err
    assert (out / "episode_0.npz").stat().st_mtime_ns == mtime  # finished episodes are not redone
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["episodes"][:2] == s["episodes"][:2]
    assert s2["episodes"][2] == s["episodes"][2]  # same seed, same episode


@pytest.mark.parametrize("argv,message", [
    (["--task", "cartpole-balance"], "unknown task 'cartpole-balance'; known tasks: cartpole-swingup"),
    (["--task", "walker-walk", "--particles", "0"], "n_particles=0 must be an integer >= 1"),
    (["--task", "walker-walk", "--horizon", "0"], "horizon=0.0 must be a finite number > 0"),
    (["--task", "walker-walk", "--beta", "-1"], "beta=-1.0 must be >= 0"),
    (["--task", "walker-walk", "--episodes", "0"], "--episodes 0 must be >= 1"),
    (["--task", "walker-walk", "--backend", "brax"], "--backend 'brax' is not known"),
    (["--task", "walker-walk", "--device", "tpu"], "--device 'tpu' is not valid; allowed: cpu, cuda, cuda:N"),
    (["--task", "walker-walk", "--model", "ckpt.pt"], "--model 'ckpt.pt'"),
    (["--task", "walker-walk", "--precision", "tf32"], "--precision tf32 applies to a learned model"),
    (["--task", "walker-walk", "--precision", "bf16"], "--precision bf16 applies to a learned model"),
    (["--task", "walker-walk", "--precision", "fp8"], "argument --precision: invalid choice: 'fp8'"),
    (["--task", "walker-walk", "--disagreement-penalty", "1"], "--disagreement-penalty 1.0 applies to a learned ensemble"),
    (["--task", "walker-walk", "--disagreement-penalty", "-1"], "disagreement_penalty=-1.0 must be finite and >= 0"),
    (["--task", "walker-walk", "--gaussian-mean"], "--gaussian-mean applies to a stochastic checkpoint"),
])
def test_evaluate_usage_errors_exit_2_with_a_clear_message(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        evaluate.main([*argv, "--device", "cpu", "--out", str(tmp_path)] if "--device" not in argv
                      else [*argv, "--out", str(tmp_path)])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA message")
def test_cuda_without_cuda_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        evaluate.main(["--task", "walker-walk", "--device", "cuda", "--out", str(tmp_path)])
    assert e.value.code == 2
    assert "CUDA is not available on this machine" in capsys.readouterr().err


def test_default_device_is_announced(capsys):
    dev = resolve_device(None)
    assert dev.type == ("cuda" if torch.cuda.is_available() else "cpu")
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"using device {dev}" in err


def test_bench_writes_records_and_a_table(tmp_path):
    out = tmp_path / "b"
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "2", "--repeats", "2",
                       "--particles", "8", "--out", str(out)]) == 0
    data = json.loads((out / "bench.json").read_text())
    assert data["matmul_peak_tflops"] > 0
    recs = data["records"]
    assert [(r["task"], r["impl"], r["n_envs"]) for r in recs] == [
        ("cartpole-swingup", "true/mujoco-c", 1), ("cartpole-swingup", "true/mujoco-c", 2),
        ("cartpole-swingup", "learned/torch-eager", 1), ("cartpole-swingup", "learned/torch-eager", 2)]
    for r in recs:
        assert r["latency_ms"] > 0 and r["steps_per_s"] == pytest.approx(r["n_envs"] * 1e3 / r["latency_ms"])
        assert {"task", "impl", "device", "n_envs", "latency_ms", "steps_per_s", "flop_per_s"} <= set(r)
    learned = recs[3]
    # 5 members x 2 envs x 8 particles x 125 steps x the 6-128-128-5 MLP, per measured second
    flops = 5 * 2 * 8 * 125 * 2 * (6 * 128 + 128 * 128 + 128 * 5)
    assert learned["flop_per_s"] == pytest.approx(flops / (learned["latency_ms"] / 1e3))
    md = (out / "bench.md").read_text()
    assert "| cartpole-swingup | true/mujoco-c |" in md and data["device_name"] in md
    # what the Warp kernels were compiled to, and against which CUDA (issue 3's timings depend on it)
    assert data["warp_cuda_output"] == "cubin" and data["warp_cuda_toolkit"].count(".") == 1
    from warpmb.kernels import rollout
    assert data["stage_rows"] == rollout.STAGE_ROWS  # the subprocess reads the same WARPMB_STAGE_ROWS
    assert data["gemm"].startswith(f"{rollout.GEMM} (fp32 {rollout.gemm_for('fp32')}, tf32 ")
    assert f"GEMM {data['gemm']} (WARPMB_GEMM)" in md
    assert data["min_blocks"] == rollout.MIN_BLOCKS and "(WARPMB_MIN_BLOCKS)" in md
    assert "Warp CUDA output: cubin" in md and f"Warp's toolkit {data['warp_cuda_toolkit']}" in md


def test_bench_times_learned_models_at_each_precision(tmp_path):
    out = tmp_path / "b"
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "--repeats", "1",
                       "--particles", "4", "--impls", "true/mujoco-c", "learned/warp", "--precision", "fp32", "tf32",
                       "--out", str(out)]) == 0
    data = json.loads((out / "bench.json").read_text())
    assert data["matmul_peak_tf32_tflops"] > 0
    got = [(r["impl"], r["precision"], r["tiling"]) for r in data["records"]]
    assert got == [("true/mujoco-c", "fp64", None), ("learned/warp", "fp32", "auto:16x16x128"),
                   ("learned/warp", "tf32", "auto:16x16x128-tf32")]
    assert "TF32 (torch with TF32 on) matmul peak" in (out / "bench.md").read_text()


def test_bench_times_mixed_precision_in_warp_and_torch(tmp_path):
    """--precision fp16 bf16: the Warp rollout and the torch baseline each at both, their peaks measured."""
    out = tmp_path / "b"
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "--repeats", "1",
                       "--particles", "4", "--impls", "learned/warp", "learned/torch-eager", "--precision", "fp16",
                       "bf16", "--out", str(out)]) == 0
    data = json.loads((out / "bench.json").read_text())
    assert data["matmul_peak_fp16_tflops"] > 0 and data["matmul_peak_bf16_tflops"] > 0
    got = [(r["impl"], r["precision"], r["tiling"]) for r in data["records"]]
    assert got == [("learned/warp", "fp16", "auto:16x16x128-fp16"), ("learned/torch-eager", "fp16", None),
                   ("learned/warp", "bf16", "auto:16x16x128-bf16"), ("learned/torch-eager", "bf16", None)]
    md = (out / "bench.md").read_text()
    assert "fp16 (fp16 operands, fp32 accumulation) matmul peak (measured)" in md and "| learned/warp | det | bf16 |" in md


def test_bench_times_the_stochastic_networks_beside_the_deterministic(tmp_path):
    """--models det stoch: each learned implementation on both paper networks, the record naming its model
    and counting its network's FLOPs (the Gaussian head's 2 D outputs); the true model once."""
    out = tmp_path / "b"
    assert bench.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--envs", "1", "--repeats", "1",
                       "--particles", "4", "--impls", "true/mujoco-c", "learned/warp", "--models", "det", "stoch",
                       "--out", str(out)]) == 0
    recs = json.loads((out / "bench.json").read_text())["records"]
    assert [(r["impl"], r["model"]) for r in recs] == [("true/mujoco-c", None), ("learned/warp", "det"),
                                                       ("learned/warp", "stoch")]
    # the paper's cartpole stoch network: 3 x 256 hidden, a Gaussian head; 4 particles x 125 steps x 5 members
    flops = 5 * 4 * 125 * 2 * (6 * 256 + 2 * 256 * 256 + 256 * 10)
    assert recs[2]["flop_per_s"] == pytest.approx(flops / (recs[2]["latency_ms"] / 1e3))
    assert "| cartpole-swingup | learned/warp | stoch | fp32 |" in (out / "bench.md").read_text()


def test_bench_skips_torch_compile_for_the_stochastic_networks(capsys):
    jobs = bench.bench_jobs(["walker-walk"], ["fp32"], ["det", "stoch"],
                            ["true/mujoco-warp", "learned/warp-graph", "learned/torch-compile"], [1], [None])
    assert [(j[1], j[5]) for j in jobs] == [("true/mujoco-warp", "det"), ("learned/warp-graph", "det"),
                                            ("learned/torch-compile", "det"), ("learned/warp-graph", "stoch")]
    assert "skipping learned/torch-compile for the stoch networks: torch.compile cannot trace" in capsys.readouterr().err


@pytest.mark.parametrize("argv,message", [
    (["--tasks", "pendulum"], "known tasks"),
    (["--models", "bayes"], "argument --models: invalid choice: 'bayes'"),
    (["--impls", "jax"], "--impls 'jax' is not known"),
    (["--envs", "0"], "--envs [0] must be >= 1"),
    (["--tiling", "16,16"], "tiling '16,16' must be three integers"),
    (["--tiling", "16,0,128"], "TileConfig.chunk must be an int >= 1"),
    (["--tiling", "8,32,128,tf32"], "--tiling 8x32x128-tf32: give the precision with --precision tf32"),
    (["--tiling", "8,32,128,fp16"], "--tiling 8x32x128-fp16: give the precision with --precision fp16"),
    (["--tiling", "8,32,128,fp8"], "tiling '8,32,128,fp8': TileConfig.precision 'fp8' is not known"),
    (["--precision", "int8"], "argument --precision: invalid choice: 'int8'"),
    (["--tasks", "walker-walk", "--impls", "learned/warp", "--tiling", "64,128,256"],
     "--tiling 64x128x256 at fp32: walker-walk's det block needs 319344 bytes of shared memory, above the 262144 per "
     "block of"),
    (["--tasks", "walker-walk", "--impls", "learned/warp", "--tiling", "64,128,256"],
     "; these fit: 32x128x256, 16x128x256, 8x128x256, 4x128x256, 64x16x256,"),
    (["--tasks", "cartpole-swingup", "--impls", "learned/warp", "--tiling", "8,48,128"],  # a given tiling never falls back
     "--tiling 8x48x128 at fp32: cartpole-swingup's det network cannot run it: TileConfig.chunk must divide the hidden "
     "width 128, got chunk=48"),
    (["--tasks", "cartpole-swingup", "--impls", "learned/warp", "--tiling", "8,32,128,register", "--precision", "tf32"],
     "--tiling 8x32x128-register at tf32: cartpole-swingup's det network cannot run it: the register GEMM computes in "
     "fp32, fp16 or bf16, not tf32"),
    (["--tasks", "cartpole-swingup", "--impls", "learned/warp", "--tiling", "8,16,120,register"],
     "the register GEMM needs a hidden width that is a multiple of 32 (got 128), a chunk that is a multiple of 4 (got "
     "16) and whole warps per block (got block_dim 120)"),
])
def test_bench_usage_errors(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        bench.main(["--device", "cpu", *argv, "--out", str(tmp_path)])
    assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU refusal")
def test_bench_refuses_cuda_graphs_on_the_cpu(tmp_path, capsys):
    with pytest.raises(SystemExit):
        bench.main(["--device", "cpu", "--impls", "learned/torch-graph", "--out", str(tmp_path)])
    assert "needs CUDA" in capsys.readouterr().err


def test_warmup_compiles_the_paper_network(capsys):
    from warpmb import warmup
    assert warmup.main(["--device", "cpu", "--tasks", "cartpole-swingup", "--models", "det", "--no-true"]) == 0
    assert f"learned/warp det   {'auto B=5':24s} tiled" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        warmup.main(["--device", "cpu", "--models", "bayes"])
    assert e.value.code == 2


def test_bench_runs_as_a_fresh_process_with_the_warp_planner(tmp_path):
    """A subprocess, so nothing the test session initialised (Warp, the kernel cache) is reused."""
    import os
    import subprocess
    import sys
    out = tmp_path / "b"
    r = subprocess.run([sys.executable, "-m", "warpmb.bench", "--device", "cpu", "--tasks", "cartpole-swingup",
                        "--envs", "1", "--repeats", "1", "--particles", "4", "--impls", "learned/warp-graph",
                        "--out", str(out)], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert r.returncode == 0, r.stderr[-2000:]
    recs = json.loads((out / "bench.json").read_text())["records"]
    assert [x["impl"] for x in recs] == ["learned/warp-graph"] and recs[0]["latency_ms"] > 0
    assert recs[0]["tiling"] == "auto:16x16x128"  # on the CPU "auto" is the default TileConfig


def test_reward_discrepancy_aligns_the_plans_step_with_the_observed_reward():
    rewards = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]])  # rewards[:, j] observed at (j + 1) * 0.01 s
    pred = [(k, np.array([1.0])) for k in range(6)]
    # model step = control step: the reward of the planned step itself
    np.testing.assert_allclose(metrics.reward_discrepancy(pred, rewards, 0.01, 0.01)[:, 0], 1.0 - rewards[0])
    # 0.04 s: the reward 4 control steps on, for the plans the episode outlasted
    np.testing.assert_allclose(metrics.reward_discrepancy(pred, rewards, 0.04, 0.01)[:, 0], 1.0 - rewards[0, 3:])
    # 0.025 s: halfway between the rewards at 0.02 s and 0.03 s (was rounded to 0.02 s)
    d = metrics.reward_discrepancy(pred, rewards, 0.025, 0.01)[:, 0]
    np.testing.assert_allclose(d, 1.0 - 0.5 * (rewards[0, 1:5] + rewards[0, 2:6]))
    # a model step finer than the control step: the first control step's reward
    np.testing.assert_allclose(metrics.reward_discrepancy(pred, rewards, 0.005, 0.01)[:, 0], 1.0 - rewards[0])
    assert metrics.reward_discrepancy([], rewards, 0.01, 0.01).shape == (0, 1)


def test_horizon_reward_discrepancy_compares_the_plans_mean_with_the_span_then_observed():
    rewards = np.array([[0.1, 0.2, 0.3, 0.4, 0.5], [1.0, 1.0, 1.0, 1.0, 1.0]])
    pred = [(k, np.array([0.5, 1.0])) for k in range(5)]
    d = metrics.horizon_reward_discrepancy(pred, rewards, 0.03, 0.01)  # 3 control steps of horizon
    np.testing.assert_allclose(d, [[0.5 - 0.2, 0.0], [0.5 - 0.3, 0.0], [0.5 - 0.4, 0.0]])  # plans 3, 4 too late
    assert metrics.horizon_reward_discrepancy(pred, rewards, 0.1, 0.01).shape == (0, 2)
