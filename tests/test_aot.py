"""Compiling the fused rollout for a GPU on a machine without one (``python -m warpmb.warmup --aot``):
the cubin lands under the cache entry a CUDA launch with the tiling's block_dim looks up, in the folder
that ``WARP_CACHE_PATH`` names on the GPU machine; the CUDA source has one cuBLASDx GEMM per matmul shape
for TF32, or none with the scalar GEMM."""

import dataclasses
import re

import pytest
import torch
import warp as wp

from warpmb import warmup
from warpmb.config import paper_planner
from warpmb.ensemble import EnsembleMLP, paper_ensemble
from warpmb.kernels import ensemble_mlp, rollout


def _small_cartpole_params():
    """A 2-member 2x32 deterministic network for cartpole (obs 5, act 1): quick to compile."""
    torch.manual_seed(0)
    model = EnsembleMLP(5, 1, ensemble_size=2, hidden_layers=2, hidden_units=32, activation="swish", head="deterministic", dt=0.01)
    return ensemble_mlp.params_from_torch(model)


def test_aot_cubin_is_where_a_cuda_launch_looks():
    params = _small_cartpole_params()
    tiling = rollout.TileConfig(8, 32, 128)
    files = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)
    kernel = rollout._fused_kernel_for(params, "cartpole-swingup", tiling)[0]
    entry = kernel.module.get_module_identifier(tiling.block_dim)  # what Module.load(cuda, block_dim=128) opens
    assert kernel.module.options["block_dim"] != tiling.block_dim  # the module's own default is left as it was
    assert [f.name for f in files] == [f"{entry}.sm90.cubin"]
    assert files[0].parent.name == entry and files[0].stat().st_size > 10_000


def test_warmup_aot_writes_what_a_launch_on_the_target_gpu_looks_up(tmp_path, capsys):
    """The paper cartpole network at one environment: the tiling auto picks on an H100/H200 (132 SMs,
    227 KiB of shared memory per block), its sm_90 cubin under DIR/<warp-lang version>/<cache entry>,
    and the process's own kernel cache left where it was."""
    own_cache = wp.config.kernel_cache_dir
    assert warmup.main(["--aot", str(tmp_path), "--tasks", "cartpole-swingup", "--models", "det", "--no-true",
                        "--envs", "1"]) == 0
    assert wp.config.kernel_cache_dir == own_cache
    params = ensemble_mlp.params_from_torch(paper_ensemble("cartpole-swingup", kind="det", seed=None))
    particles = paper_planner("cartpole").n_particles
    tiling = rollout.pick_tiling(params, particles, warmup.H100_SMS, warmup.H100_SHARED_BYTES)
    module = rollout._fused_kernel_for(params, "cartpole-swingup", tiling)[0].module
    entry = module.get_module_identifier(tiling.block_dim)
    cubin = tmp_path / wp.config.version / entry / f"{entry}.sm90.cubin"
    assert cubin.is_file() and cubin.stat().st_size > 10_000
    err = capsys.readouterr().err
    assert f"cartpole-swingup   learned/warp det   {tiling!s:24s} sm_90" in err
    assert f"run the GPU machine with WARP_CACHE_PATH={tmp_path} and warp-lang {wp.config.version}" in err


@pytest.mark.parametrize("argv,message", [
    (["--arch", "80"], "--arch applies only with --aot DIR"),
    (["--sms", "108", "--shared-bytes", "166912"], "--sms, --shared-bytes apply only with --aot DIR"),
    (["--aot", "DIR", "--device", "cpu"], "--device cpu does not apply with --aot"),
    (["--aot", "DIR", "--arch", "0"], "--arch 0 must be >= 1"),
    (["--aot", "DIR", "--tasks", "walker-walk", "--models", "det", "--tiling", "64,32,256", "--shared-bytes",
      "100000"], "walker-walk det tiling 64x32x256 cannot launch on the --aot GPU (100000 shared bytes per block)"),
])
def test_warmup_aot_usage_errors_exit_2(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        warmup.main([str(tmp_path / "aot") if a == "DIR" else a for a in argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "aot").exists()  # refused before anything is written


def test_every_matmul_shape_gets_its_own_gemm():
    """The 2x32 cartpole network's TF32 rollout in 16-row weight chunks multiplies (8x16)(16x32) in the input
    and hidden layers and (8x16)(16x5) in the head: two TF32 cuBLASDx GEMMs in the sm_90 source. With the
    matmul in one generic @wp.func, TF32 got a single GEMM for all of them (the H100 crash of 2026-12-16:
    the head's wrote past its tile). The fp32 cuBLASDx build (TileConfig.gemm "mathdx", not the default)
    goes through the same code with another dtype; it is checked on a GPU (tests/test_gpu.py), not
    compiled here: each GEMM of these builds costs CI ~15 s."""
    params = _small_cartpole_params()
    tiling = rollout.TileConfig(8, 16, 128, "tf32", gemm="mathdx")
    cubin = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)[0]
    src = (cubin.parent / f"{cubin.parent.name}.cu").read_text()
    gemms = set(re.findall(r"\bdot_(\d+)_(\d+)_(\d+)_90_128_\d+_\d+_\d+_(\d+)_(\d+)_", src))
    # (M, N, K, A and B precision codes: 4 tf32, 5 fp32 in the symbols Warp 1.19/1.20 generate)
    assert gemms == {("8", "32", "16", "4", "4"), ("8", "5", "16", "4", "4")}


def test_mixed_precision_gemms_take_16_bit_inputs_and_accumulate_in_fp32():
    """fp16 (TileConfig.precision) with auto's GEMM, cuBLASDx: the same two GEMM shapes, each with fp16 A
    and B and an fp32 C in the sm_90 source (precision codes 3 fp16, 2 bf16, 5 fp32 in the symbols Warp
    1.20 generates); bf16 with the scalar GEMM compiles without one. One cuBLASDx build, ~30 s here."""
    params = _small_cartpole_params()
    assert rollout.gemm_for("fp16", "auto") == "mathdx" and rollout.gemm_for("bf16", "scalar") == "scalar"
    cubin = rollout.compile_rollout_aot(params, "cartpole-swingup", rollout.TileConfig(8, 16, 128, "fp16"), arch=90)[0]
    src = (cubin.parent / f"{cubin.parent.name}.cu").read_text()
    gemms = set(re.findall(r"\bdot_(\d+)_(\d+)_(\d+)_90_128_\d+_\d+_\d+_(\d+)_(\d+)_(\d+)_", src))
    assert gemms == {("8", "32", "16", "3", "3", "5"), ("8", "5", "16", "3", "3", "5")}
    scalar = rollout.compile_rollout_aot(params, "cartpole-swingup",
                                         rollout.TileConfig(8, 32, 128, "bf16", gemm="scalar"), arch=90)[0]
    assert not _has_cublasdx_gemm(scalar) and scalar.stat().st_size > 10_000


def test_register_gemm_copies_weights_asynchronously_on_sm_90():
    """The register GEMM's CUDA-only code (kernels/dense_layer.py; the CPU tests run its plain copies):
    its sm_90 PTX stages the weight slices with cp.async (committed and waited for in groups) and reads
    shared memory in 16-byte vectors, and it holds no cuBLASDx GEMM (cartpole's head keeps the scalar one: register_head)."""
    params = _small_cartpole_params()
    tiling = rollout.TileConfig(32, 16, 128, gemm="register")
    ptx = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90, use_ptx=True)[0]
    text = ptx.read_text()
    assert ptx.suffix == ".ptx" and "cp.async.cg.shared.global" in text
    assert "cp.async.commit_group" in text and "cp.async.wait_group" in text
    assert "ld.shared.v4.f32" in text
    cubin = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)[0]
    assert not _has_cublasdx_gemm(cubin)


def _cubin_register_count(path) -> int:
    """Registers per thread of the (single) kernel in an sm_XX cubin: EIATTR_REGCOUNT (0x2f) of its .nv.info."""
    import struct
    b = path.read_bytes()
    shoff, = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    hdrs = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]
    names = hdrs[shstrndx][4]
    info = next(b[h[4]:h[4] + h[5]] for h in hdrs if b[names + h[0]:].startswith(b".nv.info\0"))
    i, counts = 0, []
    while i < len(info):
        fmt, attr = info[i], info[i + 1]
        if fmt == 0x04:  # EIFMT_SVAL: u16 size, payload
            size, = struct.unpack_from("<H", info, i + 2)
            if attr == 0x2F:
                counts.append(struct.unpack_from("<II", info, i + 4)[1])
            i += 4 + size
        else:
            i += 4 if fmt == 0x03 else 2
    return max(counts)


def test_blocks_over_256_threads_get_a_register_cap(monkeypatch):
    """A 512-thread block launches only with <= 128 registers per thread (64K per SM): register_cap puts
    that limit into the cubin. Without it the paper walker network's 512-thread kernel takes 164 registers
    (2026-12-22; the small cartpole network's took 143 on 2026-12-16, 127 since its activations run 8 rows at
    a time), too many to launch; up to 256 threads the compiler keeps its own limit."""
    assert rollout.register_cap(128) is None and rollout.register_cap(256) is None
    assert rollout.register_cap(512) == 128 and rollout.register_cap(1024) == 64
    assert rollout.register_cap(288) == 224 and rollout.register_cap(384) == 168  # whole warps, 8 at a time
    assert rollout.register_cap(256, min_blocks=2) == 128 and rollout.register_cap(128, min_blocks=2) is None
    with pytest.raises(ValueError, match="3 block\\(s\\) of 1024 threads per SM .* are 96 warps; an SM holds 64"):
        rollout.register_cap(1024, min_blocks=3)
    assert rollout.TileConfig(8, 32, 256, min_blocks=2).max_registers == 128  # the cap is the config's
    params = ensemble_mlp.params_from_torch(paper_ensemble("walker-walk", "cpu", "det"))
    tiling = rollout.TileConfig(8, 32, 512, min_blocks=1)
    assert tiling.max_registers == 128
    capped = _cubin_register_count(rollout.compile_rollout_aot(params, "walker-walk", tiling, arch=90)[0])
    monkeypatch.setattr(rollout.TileConfig, "max_registers", property(lambda self: None))
    free = _cubin_register_count(rollout.compile_rollout_aot(params, "walker-walk", tiling, arch=90)[0])
    assert 0 < capped <= 128 < free


def _has_cublasdx_gemm(cubin) -> bool:
    return bool(re.search(r"\bdot_\d+_\d+_\d+_90_", (cubin.parent / f"{cubin.parent.name}.cu").read_text()))


def test_gemm_choice_reaches_the_cuda_source():
    """TileConfig.gemm (default WARPMB_GEMM): auto and scalar build the fp32 rollout with Warp's scalar GEMM (no
    cuBLASDx GEMM in the sm_90 source; one cache entry); mathdx sets the module's enable_mathdx_gemm, so
    another cache entry (not compiled here, see above); auto takes cuBLASDx for TF32 (in its source),
    and the scalar GEMM refuses TF32 (it would compute in fp32)."""
    params = _small_cartpole_params()
    fp32, tf32 = rollout.TileConfig(8, 32, 128), rollout.TileConfig(8, 32, 128, "tf32")
    cubins, entries = {}, {}
    for gemm in ("auto", "scalar", "mathdx"):
        tiling = dataclasses.replace(fp32, gemm=gemm)
        module = rollout._fused_kernel_for(params, "cartpole-swingup", tiling)[0].module
        entries[gemm] = (module.get_module_identifier(tiling.block_dim), module.options["enable_mathdx_gemm"])
        if gemm != "mathdx":
            cubins[gemm] = rollout.compile_rollout_aot(params, "cartpole-swingup", tiling, arch=90)[0]
    assert not _has_cublasdx_gemm(cubins["auto"]) and not _has_cublasdx_gemm(cubins["scalar"])
    assert cubins["auto"].parent == cubins["scalar"].parent and cubins["scalar"].parent.name == entries["scalar"][0]
    assert entries["auto"] == entries["scalar"] and entries["scalar"][1] is False
    assert entries["mathdx"][1] is True and entries["mathdx"][0] != entries["scalar"][0]
    assert rollout.gemm_for("tf32", "auto") == "mathdx" and rollout.gemm_for("fp32", "auto") == "scalar"
    tf32_auto = dataclasses.replace(tf32, gemm="auto")
    assert _has_cublasdx_gemm(rollout.compile_rollout_aot(params, "cartpole-swingup", tf32_auto, arch=90)[0])
    with pytest.raises(ValueError, match="tf32.*WARPMB_GEMM=mathdx or auto"):
        rollout._fused_kernel_for(params, "cartpole-swingup", dataclasses.replace(tf32, gemm="scalar"))


def test_gemm_env_value_is_checked(monkeypatch):
    """WARPMB_GEMM is read when a TileConfig is made (not at import) and checked there."""
    monkeypatch.setenv("WARPMB_GEMM", "cublas")
    with pytest.raises(ValueError, match="WARPMB_GEMM='cublas' is not allowed; use one of auto, scalar, mathdx"):
        rollout._gemm_from_env()
    with pytest.raises(ValueError, match="WARPMB_GEMM='cublas'"):
        rollout.TileConfig()
    monkeypatch.setenv("WARPMB_GEMM", "scalar")
    assert rollout._gemm_from_env() == "scalar" and rollout.GEMM == "scalar"
    assert rollout.TileConfig().gemm == "scalar" and rollout.TileConfig(gemm="mathdx").gemm == "mathdx"
    with pytest.raises(ValueError, match="TileConfig.gemm 'cublas' is not known"):
        rollout.TileConfig(gemm="cublas")


def test_min_blocks_env_value_is_checked(monkeypatch):
    for bad in ("0", "two", "33"):
        monkeypatch.setenv("WARPMB_MIN_BLOCKS", bad)
        with pytest.raises(ValueError, match=f"WARPMB_MIN_BLOCKS='{bad}' is not allowed; use a block count per SM"):
            rollout._min_blocks_from_env()
    monkeypatch.setenv("WARPMB_MIN_BLOCKS", "2")
    assert rollout._min_blocks_from_env() == 2 and rollout.MIN_BLOCKS == 2
    assert rollout.TileConfig(8, 32, 512).min_blocks == 2 and rollout.TileConfig(8, 32, 512).max_registers == 64
