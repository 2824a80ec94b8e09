"""Compiling the fused rollout for a GPU on a machine without one (tools/aot_compile.py): the cubin
lands under the cache entry a CUDA launch with the tiling's block_dim looks up."""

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
