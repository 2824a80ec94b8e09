"""Compiling the fused rollout for a GPU on a machine without one (tools/aot_compile.py): the cubin
lands under the cache entry a CUDA launch with the tiling's block_dim looks up; the CUDA source has one
cuBLASDx GEMM per matmul shape in both precisions."""

import re

import pytest
import torch

from warpmb.ensemble import EnsembleMLP
from warpmb.kernels import ensemble_mlp, rollout


def test_aot_cubin_is_where_a_cuda_launch_looks():
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=32, activation="swish", head="deterministic", dt=0.01)
    params = ensemble_mlp.params_from_torch(model)
    tiling = rollout.TileConfig(8, 32, 128)
    files = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)
    kernel = rollout._fused_kernel_for(params, "cartpole-swingup", tiling)[0]
    entry = kernel.module.get_module_identifier(tiling.block_dim)  # what Module.load(cuda, block_dim=128) opens
    assert kernel.module.options["block_dim"] != tiling.block_dim  # the module's own default is left as it was
    assert [f.name for f in files] == [f"{entry}.sm90.cubin"]
    assert files[0].parent.name == entry and files[0].stat().st_size > 10_000


@pytest.mark.parametrize("precision", ["fp32", "tf32"])
def test_every_matmul_shape_gets_its_own_gemm(precision):
    """The 2x32 cartpole network's rollout multiplies (8x16)(16x32) in the input layer, (8x32)(32x32) in
    the hidden one and (8x32)(32x5) in the head: three cuBLASDx GEMMs in the sm_90 source. With the
    matmul in one generic @wp.func, TF32 got a single GEMM for all three (the H100 crash of 2026-12-16)."""
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=32, activation="swish", head="deterministic", dt=0.01)
    params = ensemble_mlp.params_from_torch(model)
    tiling = rollout.TileConfig(8, 32, 128, precision)
    cubin = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)[0]
    src = (cubin.parent / f"{cubin.parent.name}.cu").read_text()
    gemms = set(re.findall(r"\bdot_(\d+)_(\d+)_(\d+)_90_128_", src))
    assert gemms == {("8", "32", "16"), ("8", "32", "32"), ("8", "5", "32")}  # (M, N, K)
