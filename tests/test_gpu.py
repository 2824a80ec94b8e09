"""GPU checks: mujoco-warp on CUDA (horizon loop in a CUDA graph) agrees with C MuJoCo's rollout; CUDA-graph
training equals eager training; the fp32 rollout (either GEMM) matches torch, the TF32 one is honoured and
close to it, the fp16/bf16 ones match torch at the same precision."""

import numpy as np
import pytest
import torch

from warpmb.backends.mujoco_c import MujocoCRollout
from warpmb.backends.mujoco_warp import MujocoWarp
from warpmb.tasks import TASK_NAMES, get_task

from .helpers import advanced_env, random_actions, start_of

# float32 mujoco-warp vs float64 C MuJoCo after 10 plan steps (absolute, in observation units).
# Measured on an H100 (2026-12-13): max error 5e-7 cartpole / ball_in_cup, 4e-6 finger, 1.8e-4
# walker (contacts, 40 physics steps), 3.6e-4 humanoid over its first 3 plan steps (its contacts
# are chaotic in float32, NOTES).
OBS_ATOL = {"humanoid-stand": 2e-3}
DEFAULT_ATOL = 1e-3
# Two replays of the captured graph differ in the last bits where mujoco-warp accumulates with float
# atomics (contacts; measured 1.1e-5 on walker-walk); worlds that were not reset would differ by O(1).
REPLAY_ATOL = 1e-4


@pytest.mark.gpu
@pytest.mark.parametrize("name", TASK_NAMES)
def test_mujoco_warp_cuda_graph_matches_c_rollout(name):
    task = get_task(name)
    envs = [advanced_env(task, seed=s) for s in (1, 2)]
    start = start_of(task, envs, "cuda")
    t = 3 if name == "humanoid-stand" else 10
    acts = random_actions(task, (2, 8, t))
    ref = MujocoCRollout(task, task.control_dt).rollout(start, acts, need_obs=True)
    mw = MujocoWarp(task, task.control_dt, "cuda")
    out = mw.rollout(start, acts.cuda(), need_obs=True)
    assert mw._graph is not None
    again = mw.rollout(start, acts.cuda(), need_obs=True)  # replaying the graph resets every world
    torch.testing.assert_close(again.obs, out.obs, rtol=0, atol=REPLAY_ATOL)
    err = (out.obs.cpu() - ref.obs).abs().amax(dim=(0, 1, 3))
    print(f"{name}: max |obs error| per plan step {err.tolist()}")
    torch.testing.assert_close(out.obs.cpu(), ref.obs, rtol=0, atol=OBS_ATOL.get(name, DEFAULT_ATOL))
    torch.testing.assert_close(out.rewards.cpu(), ref.rewards, rtol=0, atol=1e-3)


# Weights after 60 Adam updates, graph vs eager. Adam divides by sqrt(v), so a weight whose gradient is
# close to 0 turns last-bit differences between the two paths' kernels into steps of up to ~lr (3e-3 here):
# measured on an H100 (2026-12-16) one of 192 stochastic-model weights 3.3e-5 apart while all 60 losses
# agreed to 1e-4. A real divergence (an update skipped or replayed) moves every weight by ~lr.
PARAM_ATOL = 2e-4


@pytest.mark.gpu
@pytest.mark.parametrize("model_type,extra", [("det", {"input_noise": 0.05}), ("stoch", {}), ("det", {"schedule": True})])
def test_cuda_graph_training_equals_eager(tmp_path, model_type, extra):
    """train(cuda_graph=True) replays each update from a CUDA graph (warm-up updates undone): the same
    losses and weights as the eager loop on the same device, also across horizons of the schedule
    and a resume."""
    from warpmb import train as T

    from .test_train import synthetic_dataset, tiny
    data = synthetic_dataset(tmp_path / "data", obs_noise=0.05)
    cfg = tiny(model_type=model_type, **extra)
    eager, _ = T.train(cfg, data, tmp_path / "eager.pt", device="cuda", progress=False)
    T.train(cfg, data, tmp_path / "graph.pt", device="cuda", progress=False, cuda_graph=True, stop_after=30)
    graphed, _ = T.train(cfg, data, tmp_path / "graph.pt", device="cuda", progress=False, cuda_graph=True)
    le = [r["loss"] for r in T.load_checkpoint(tmp_path / "eager.pt")[1]["history"]]
    lg = [r["loss"] for r in T.load_checkpoint(tmp_path / "graph.pt")[1]["history"]]
    np.testing.assert_allclose(lg, le, rtol=1e-4, atol=1e-6)
    for a, b in zip(graphed.parameters(), eager.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=PARAM_ATOL)


@pytest.mark.gpu
@pytest.mark.parametrize("tiling", [(8, 32, 256), (64, 32, 256)])  # auto's picks at B = 1 and at B >= 16
def test_tf32_rollout_is_honoured_and_close_to_torch(tiling):
    """The tiled rollout with TileConfig(precision="tf32") on CUDA: it differs from the fp32 kernel
    (TF32 is really used) and stays within TF32 tolerances of the fp32 torch loop over 20 steps of
    the paper's walker network; the fp32 kernel stays within fp32 ones."""
    import warp as wp

    from warpmb.kernels import ensemble_mlp, rollout

    from .test_kernel_rollout import _actions, _model, _reference, _task_data
    model, task = _model("walker-3x256-det")
    start, actions = _task_data(task.name)[0], _actions(task, t=20)
    ref = _reference(model, task, start, actions)
    params = ensemble_mlp.params_from_torch(model.to("cuda"))
    b, p, t, _ = actions.shape
    got = {}
    for precision in ("fp32", "tf32"):
        ws = rollout.allocate_rollout_workspace(params, b, p, t, "fixed", "tiled", rollout.TileConfig(*tiling, precision))
        ret = torch.zeros((b, p), device="cuda")
        obs = torch.zeros((model.ensemble_size, b * p, t, task.obs_dim), device="cuda")
        rollout.ensemble_rollout(params, task.name, wp.from_torch(start.cuda()), wp.from_torch(actions.cuda()),
                                 wp.from_torch(ret), ws, obs_out=wp.from_torch(obs))
        got[precision] = dict(returns=ret.cpu(), obs=obs.cpu())
    scale = float(ref["obs"].abs().max())
    torch.testing.assert_close(got["fp32"]["obs"], ref["obs"], rtol=0, atol=1e-4 * scale)
    torch.testing.assert_close(got["tf32"]["obs"], ref["obs"], rtol=0, atol=2e-2 * scale)
    torch.testing.assert_close(got["tf32"]["returns"], ref["returns"], rtol=2e-2, atol=2e-2)
    assert float((got["tf32"]["obs"] - got["fp32"]["obs"]).abs().max()) > 1e-6 * scale


@pytest.mark.gpu
@pytest.mark.parametrize("case,tiling", [
    ("walker-3x256-det", (8, 32, 256)),      # auto at B = 1
    ("walker-3x256-det", (64, 32, 256)),     # auto at B >= 16
    ("walker-3x512-gauss", (32, 32, 256)),   # auto at B >= 16 at 16 bits (fp32 fits 16 rows only)
])
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
@pytest.mark.parametrize("gemm", ["mathdx", "scalar", "register"])  # mathdx: auto's choice at 16 bits (tensor cores)
def test_mixed_precision_rollout_on_cuda_matches_torch_at_that_precision(gemm, precision, case, tiling):
    """fp16/bf16 matmul inputs with fp32 accumulation on CUDA, every GEMM: the tiled rollout equals the
    torch loop that rounds the same inputs (on the CPU) over 20 steps to 1e-3 of the observations'
    scale, is farther from the fp32 loop than that, and torch's own mixed precision on CUDA
    (TorchEnsembleDynamics, torch.bmm with fp32 output) agrees with both."""
    import warp as wp

    from warpmb.backends.learned import TorchEnsembleDynamics, torch_matmul_precision
    from warpmb.backends.protocol import StartStates
    from warpmb.kernels import ensemble_mlp, rollout

    from .test_kernel_rollout import _actions, _model, _reference, _task_data
    model, task = _model(case)
    start, actions = _task_data(task.name)[0], _actions(task, t=20)
    b, p, t, _ = actions.shape
    xi = None
    if model.gaussian:
        xi = torch.randn(model.ensemble_size, b * p, t, task.obs_dim, generator=torch.Generator().manual_seed(5))
    ref = _reference(model, task, start, actions, xi=xi, low_weights=model.low_precision_weights(precision))
    fp32 = _reference(model, task, start, actions, xi=xi)
    params = ensemble_mlp.params_from_torch(model.to("cuda"))
    ws = rollout.allocate_rollout_workspace(params, b, p, t, "fixed", "tiled",
                                            rollout.TileConfig(*tiling, precision, gemm=gemm))
    ret = torch.zeros((b, p), device="cuda")
    obs = torch.zeros((model.ensemble_size, b * p, t, task.obs_dim), device="cuda")
    rollout.ensemble_rollout(params, task.name, wp.from_torch(start.cuda()), wp.from_torch(actions.cuda()),
                             wp.from_torch(ret), ws, obs_out=wp.from_torch(obs),
                             xi=wp.from_torch(xi.cuda().contiguous()) if xi is not None else None)
    scale = float(ref["obs"].abs().max())
    err = float((obs.cpu() - ref["obs"]).abs().max())
    print(f"{case} {precision} {gemm} {tiling}: max |obs - torch at {precision}| {err / scale:.2e} x scale, "
          f"|obs - fp32| {float((obs.cpu() - fp32['obs']).abs().max()) / scale:.2e} x scale")
    torch.testing.assert_close(obs.cpu(), ref["obs"], rtol=0, atol=1e-3 * scale)
    torch.testing.assert_close(ret.cpu(), ref["returns"], rtol=0, atol=1e-3 * t)
    assert float((obs.cpu() - fp32["obs"]).abs().max()) > 2 * err
    if not model.gaussian:  # (torch draws its own noise)
        with torch_matmul_precision(precision):
            out = TorchEnsembleDynamics(model, task, precision=precision).rollout(
                StartStates(start.cuda(), None, None), actions.cuda(), need_obs=True)
        mean_ref = ref["obs"].mean(0).reshape(b, p, t, -1)
        torch.testing.assert_close(out.obs.cpu(), mean_ref, rtol=0, atol=1e-3 * scale)


@pytest.mark.gpu
@pytest.mark.parametrize("case,tiling", [
    ("cartpole-2x128-det", (8, 32, 256)),    # auto at B = 1
    ("walker-3x256-det", (8, 32, 256)),
    ("walker-3x256-det", (64, 32, 256)),     # auto at B >= 16
    ("walker-3x256-det", (32, 32, 256)),
    ("walker-3x512-gauss", (16, 32, 256)),   # the Gaussian head with given noise
])
@pytest.mark.parametrize("gemm", ["scalar", "register", "mathdx"])  # innermost: the tests of one GEMM run together
def test_fp32_rollout_on_cuda_matches_torch(gemm, case, tiling):
    """The fp32 tiled rollout on CUDA with each GEMM (TileConfig.gemm: scalar, auto's fp32 choice without a
    table; register, kernels/dense_layer.py with cp.async weight staging; or cuBLASDx) equals the plain
    torch loop over 20 steps, to 1e-4 of the observations' scale (the tolerance of the fp32 part of the
    TF32 test above; the GPU sums in another order than the CPU)."""
    from warpmb.kernels import ensemble_mlp, rollout

    from .test_kernel_rollout import _actions, _model, _reference, _run, _task_data
    tiling = rollout.TileConfig(*tiling, gemm=gemm)
    model, task = _model(case)
    start, actions = _task_data(task.name)[0], _actions(task, t=20)
    b, p, t, _ = actions.shape
    xi = (torch.randn(model.ensemble_size, b * p, t, task.obs_dim, generator=torch.Generator().manual_seed(5))
          if model.gaussian else None)
    ref = _reference(model, task, start, actions, xi=xi)
    got, ws = _run(model, task, start, actions, xi=xi, tiling=tiling, device="cuda")
    assert ws.tiled
    kernel = rollout._fused_kernel_for(ensemble_mlp.params_from_torch(model), task.name, tiling)[0]
    assert kernel.module.options["enable_mathdx_gemm"] is (gemm == "mathdx")  # the GEMM asked for is the one built
    scale = float(ref["obs"].abs().max())
    torch.testing.assert_close(got["obs"], ref["obs"], rtol=0, atol=1e-4 * scale)
    torch.testing.assert_close(got["rewards"], ref["rewards"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got["returns"], ref["returns"], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(got["member_returns"], ref["member_returns"], rtol=1e-4, atol=1e-3)
