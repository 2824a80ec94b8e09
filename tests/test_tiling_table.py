"""warpmb.tiling_table: measured tilings for ``tiling="auto"``, read from bench runs; the choice is a pure
function of the table (nearest batch by ratio, then the fastest; ties broken the same way every time)."""

import json

import pytest

from warpmb import tiling_table as T
from warpmb.backends.learned_warp import WarpEnsembleDynamics
from warpmb.ensemble import paper_ensemble
from warpmb.kernels import ensemble_mlp, rollout
from warpmb.tasks import get_task

BUILD = ("scalar", 8, 1)
WALKER = "E5-31-256x3-det"


def _table(*rows):
    return T.TilingTable("NVIDIA H200", tuple(T.Entry(n, p, s, tl, ms, *b) for n, p, s, tl, ms, b in rows))


def test_choice_takes_the_nearest_compared_batch_then_the_fastest_tiling():
    """The nearest batch within a factor MAX_BATCH_RATIO (2) where two tilings or more were timed, then the
    fastest there; no entry of the network, precision and build, or none near enough: None (the rule)."""
    t = _table((WALKER, "fp32", 200, "8x32x256", 3.2, BUILD), (WALKER, "fp32", 200, "8x32x512", 3.0, BUILD),
               (WALKER, "fp32", 1600, "64x32x256", 16.6, BUILD), (WALKER, "fp32", 1600, "32x32x256", 21.0, BUILD),
               (WALKER, "fp32", 12800, "64x32x256", 64.6, BUILD), (WALKER, "fp32", 12800, "fallback", 60.0, BUILD),
               (WALKER, "fp32", 6400, "32x32x256", 9.0, BUILD),  # one tiling only: nothing was compared there
               (WALKER, "fp16", 200, "8x32x128", 2.0, BUILD), (WALKER, "fp16", 200, "8x32x256", 2.5, BUILD),
               (WALKER, "fp32", 200, "16x32x128", 1.0, ("mathdx", 8, 1)), (WALKER, "fp32", 200, "8x32x128", 1.1, ("mathdx", 8, 1)))
    assert t.choose(WALKER, "fp32", 200, BUILD) == "8x32x512"
    assert t.choose(WALKER, "fp32", 100, BUILD) == "8x32x512"  # half the smallest batch: still within 2x
    assert t.choose(WALKER, "fp32", 99, BUILD) is None and t.choose(WALKER, "fp32", 700, BUILD) is None  # too far
    assert t.choose(WALKER, "fp32", 400, BUILD) == "8x32x512"  # 2x of 200, 4x of 1600
    assert t.choose(WALKER, "fp32", 3200, BUILD) == "64x32x256"  # 1600 and 6400 are 2x off; 6400 compared none
    assert t.choose(WALKER, "fp32", 20000, BUILD) == "fallback"  # measured fastest at 12800
    assert t.choose(WALKER, "fp16", 300, BUILD) == "8x32x128"  # its own precision's entries only
    assert t.choose(WALKER, "fp32", 200, ("mathdx", 8, 1)) == "16x32x128"  # its own build's
    assert t.choose(WALKER, "bf16", 200, BUILD) is None and t.choose("E5-6-128x2-det", "fp32", 200, BUILD) is None
    assert _table((WALKER, "fp32", 1600, "64x32x256", 16.6, BUILD), (WALKER, "fp32", 1600, "32x32x256", 21.0, BUILD),
                  (WALKER, "fp32", 6400, "64x32x256", 60.0, BUILD), (WALKER, "fp32", 6400, "32x32x256", 59.0, BUILD)
                  ).choose(WALKER, "fp32", 3200, BUILD) == "64x32x256"  # equally far: the smaller batch
    tie = _table((WALKER, "fp32", 200, "8x32x512", 3.0, BUILD), (WALKER, "fp32", 200, "8x16x256", 3.0, BUILD))
    assert tie.choose(WALKER, "fp32", 200, BUILD) == "8x16x256"  # equal latencies: the name that sorts first
    assert T.TilingTable.from_dict(json.loads(json.dumps(t.to_dict()))) == _table(*sorted(
        [(e.network, e.precision, e.seqs_per_member, e.tiling, e.latency_ms, (e.gemm, e.stage_rows, e.min_blocks))
         for e in t.entries], key=lambda r: (r[0], r[1], r[2], r[4], r[3])))


def test_register_entries_compete_only_while_the_gemm_is_auto():
    """also_register (WARPMB_GEMM=auto): the register GEMM's entries of the same staging rows and register
    cap are candidates beside the build's own GEMM's, the fastest wins; without it they are not."""
    reg = ("register", 8, 1)
    t = _table((WALKER, "fp32", 12800, "64x32x256", 60.1, BUILD), (WALKER, "fp32", 12800, "fallback", 70.0, BUILD),
               (WALKER, "fp32", 12800, "64x32x256-register", 42.0, reg), (WALKER, "fp32", 12800, "32x32x256-register", 48.8, reg),
               (WALKER, "fp32", 200, "8x32x256", 3.2, BUILD), (WALKER, "fp32", 200, "8x32x512", 3.0, BUILD),
               (WALKER, "fp32", 200, "8x32x256-register", 3.5, reg),
               (WALKER, "fp32", 3200, "64x32x256-register", 11.4, ("register", 0, 1)),
               (WALKER, "fp32", 3200, "32x32x256-register", 12.6, ("register", 0, 1)))
    assert t.choose(WALKER, "fp32", 12800, BUILD, also_register=True) == "64x32x256-register"
    assert t.choose(WALKER, "fp32", 12800, BUILD) == "64x32x256"
    assert t.choose(WALKER, "fp32", 200, BUILD, also_register=True) == "8x32x512"  # the scalar GEMM was faster there
    assert t.choose(WALKER, "fp32", 3200, BUILD, also_register=True) is None  # another staging build's entries
    assert rollout.TileConfig.parse(t.choose(WALKER, "fp32", 12800, BUILD, also_register=True)).gemm == "register"


def _bench(path, device_name, records, **header):
    path.write_text(json.dumps(dict(device_name=device_name, records=records, **header)))
    return path


def _rec(task, impl, b, tiling, ms, precision="fp32", tiled=True):
    return dict(task=task, impl=impl, n_envs=b, n_particles=200, tiling=tiling, latency_ms=ms, precision=precision,
                tiled=tiled)


def test_table_from_bench_runs(tmp_path, capsys):
    """Only the Warp records; 'auto:' and the precision suffix dropped, the register GEMM's kept in the name and
    its GEMM; a fallback record is 'fallback'; the
    fastest of repeated measurements kept; each header's build read in both of bench's formats."""
    new = _bench(tmp_path / "a.json", "NVIDIA H200", [
        _rec("walker-walk", "learned/warp-graph", 1, "auto:8x32x128", 4.1),
        _rec("walker-walk", "learned/warp", 1, "8x32x512", 3.1),
        _rec("walker-run", "learned/warp-graph", 1, "8x32x512", 3.0),  # the same network as walker-walk
        _rec("walker-walk", "learned/torch-graph", 1, None, 2.0),
        _rec("cartpole-swingup", "learned/warp-graph", 64, "auto:64x32x256-fp16", 9.0, "fp16"),
        _rec("cartpole-swingup", "learned/warp-graph", 16, "auto:16x16x128", 7.0, tiled=False),
        _rec("walker-walk", "learned/warp-graph", 64, "64x32x256-register", 42.0),
        _rec("walker-walk", "learned/warp-graph", 64, "auto:32x32x256-register-fp16", 48.9, "fp16"),
        dict(_rec("walker-walk", "learned/warp-graph", 64, "64x32x256-register", 80.0), model="stoch"),
    ], gemm="auto (fp32 scalar, tf32 mathdx, fp16 mathdx, bf16 mathdx)", stage_rows=8, min_blocks=1)
    old = _bench(tmp_path / "b.json", "NVIDIA H200", [_rec("walker-walk", "learned/warp-graph", 1, "8x32x256", 3.4)],
                 gemm="scalar", stage_rows=8)
    t = T.from_bench([new, old])
    cart = T.params_key(ensemble_mlp.params_from_torch(paper_ensemble("cartpole-swingup", "cpu")))
    stoch = T.params_key(ensemble_mlp.params_from_torch(paper_ensemble("walker-walk", "cpu", "stoch")))
    got = {(e.network, e.precision, e.seqs_per_member, e.tiling, e.latency_ms, e.gemm) for e in t.entries}
    assert got == {(WALKER, "fp32", 200, "8x32x128", 4.1, "scalar"), (WALKER, "fp32", 200, "8x32x512", 3.0, "scalar"),
                   (WALKER, "fp32", 200, "8x32x256", 3.4, "scalar"), (cart, "fp16", 12800, "64x32x256", 9.0, "mathdx"),
                   (cart, "fp32", 3200, "fallback", 7.0, "scalar"), (WALKER, "fp32", 12800, "64x32x256-register", 42.0, "register"),
                   (WALKER, "fp16", 12800, "32x32x256-register", 48.9, "register"),
                   (stoch, "fp32", 12800, "64x32x256-register", 80.0, "register")}  # a record's model: its network
    assert t.device_name == "NVIDIA H200" and t.choose(WALKER, "fp32", 200, BUILD) == "8x32x512"
    assert t.choose(cart, "fp16", 12800, BUILD) is None  # one tiling timed there: nothing compared
    other = _bench(tmp_path / "c.json", "NVIDIA H100 80GB HBM3", [_rec("walker-walk", "learned/warp", 1, "8x32x256", 3)])
    with pytest.raises(ValueError, match="the bench runs name 2 GPUs"):
        T.from_bench([new, other])
    assert T.main([str(new), str(old), "--out", str(tmp_path / "t.json")]) == 0
    assert T.TilingTable.from_dict(json.loads((tmp_path / "t.json").read_text())) == t
    with pytest.raises(SystemExit) as e:
        T.main([str(tmp_path / "missing.json")])
    assert e.value.code == 2 and "missing.json is not a file" in capsys.readouterr().err


def test_the_shipped_h200_table_picks_what_was_measured_fastest():
    """warpmb's table of the H200 (results/bench_learned_h200_2026-12-25: the fp32 run and the mixed-precision
    run): under WARPMB_GEMM=auto the register GEMM wherever it was timed fastest -- walker-walk's network at
    B = 1 and 2 in 8x32x256-register (2.10 ms; the rule's scalar 8x32x512 took 3.21), at B = 16 and 64 in
    64x32x256-register (42.01 ms at B = 64 against the scalar 64x32x256's 60.10), cartpole's at B = 16 and 64
    in 64x64x256-register; at fp16 walker's B = 64 in 32x32x256-register (48.86 ms against cuBLASDx's 62.18).
    With the scalar GEMM forced (WARPMB_GEMM=scalar) one scalar tiling was timed per batch: the rule's."""
    t = T.load_table("NVIDIA H200")
    assert t is not None and T.load_table("NVIDIA A100-SXM4-80GB") is None
    cart = T.params_key(ensemble_mlp.params_from_torch(paper_ensemble("cartpole-swingup", "cpu")))
    auto = dict(also_register=True)
    assert t.choose(WALKER, "fp32", 200, BUILD, **auto) == "8x32x256-register" == t.choose(WALKER, "fp32", 400, BUILD, **auto)
    assert t.choose(WALKER, "fp32", 800, BUILD, **auto) is None  # B = 4: no batch timed within 2x
    assert t.choose(WALKER, "fp32", 3200, BUILD, **auto) == "64x32x256-register" == t.choose(WALKER, "fp32", 12800, BUILD, **auto)
    assert t.choose(cart, "fp32", 12800, BUILD, **auto) == "64x64x256-register"
    assert t.choose(WALKER, "fp16", 12800, ("mathdx", 8, 1), **auto) == "32x32x256-register"
    assert t.choose(WALKER, "fp32", 12800, BUILD) is None and t.choose(WALKER, "fp32", 200, BUILD) is None


def test_the_shipped_h100_table_picks_what_was_measured_fastest():
    """warpmb's table of the H100 (results/bench_learned_h100_2026-12-25: bench.json, bench_tilings.json and
    bench_stoch.json): walker-walk's network in 8x32x256-register at B = 1 (1.86 ms; the rule's scalar 8x32x256
    2.90) and 64x64x256-register at B = 16 and 64 (36.44 ms at B = 64; the rule's 64x32x256 58.79); its 3x512
    Gaussian network, whose 64-row block does not fit, in 32x32x256-register at B = 16 and 64 (61.52 ms at
    B = 64 against the rule's 16x32x256 144.43). With the scalar GEMM forced it takes the fastest scalar tiling
    timed."""
    t = T.load_table("NVIDIA H100 80GB HBM3")
    assert t is not None and t.device_name == "NVIDIA H100 80GB HBM3"
    stoch = T.params_key(ensemble_mlp.params_from_torch(paper_ensemble("walker-walk", "cpu", "stoch")))
    auto = dict(also_register=True)
    assert t.choose(WALKER, "fp32", 200, BUILD, **auto) == "8x32x256-register"
    assert t.choose(WALKER, "fp32", 3200, BUILD, **auto) == "64x64x256-register" == t.choose(WALKER, "fp32", 12800, BUILD, **auto)
    assert t.choose(stoch, "fp32", 200, BUILD, **auto) == "8x32x256-register"
    assert t.choose(stoch, "fp32", 12800, BUILD, **auto) == "32x32x256-register"
    assert t.choose(WALKER, "fp32", 12800, BUILD) == "64x32x256"  # the scalar tilings timed: 8x32x256, 32x32x256, 64x32x256


def test_auto_tiling_of_the_backend_says_where_its_choice_comes_from(monkeypatch):
    """On the CPU the rule (TileConfig()); where a table holds the network (here one made up for this
    device) its tiling, or the fallback path; a given TileConfig is 'given'."""
    task = get_task("walker-walk")
    dyn = WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task)
    assert dyn.tiling_choice(1, 200) == (rollout.TileConfig(), "auto", "rule")
    b = T.current_build("fp32")
    table = _table((WALKER, "fp32", 200, "8x32x512", 3.0, b), (WALKER, "fp32", 200, "8x32x256", 3.2, b),
                   (WALKER, "fp32", 12800, "fallback", 1.0, b), (WALKER, "fp32", 12800, "64x32x256", 2.0, b),
                   (WALKER, "fp16", 12800, "fallback", 1.0, b), (WALKER, "fp16", 12800, "64x32x256", 2.0, b))
    monkeypatch.setattr(T, "load_table", lambda name: table)
    assert dyn._table_choice(200) == (rollout.TileConfig(8, 32, 512), "auto", "table nvidia-h200.json")
    assert dyn._table_choice(12800)[1] == "fallback"
    tiled = WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task, path="tiled")
    assert tiled._table_choice(12800) is None  # the path was given: the rule's tiling for it
    half = WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task, precision="fp16")
    assert half._table_choice(12800) is None  # the fallback computes in fp32 only: never at 16 bits
    with pytest.raises(ValueError, match="precision='fp16' needs the tiled path"):
        WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task, precision="fp16", path="fallback")
    big = WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task, tiling=rollout.TileConfig(256, 256, 256),
                               precision="bf16")
    with pytest.raises(ValueError, match="does not fit the device in tiling 256x256x256-bf16, and the per-step "
                                         "fallback computes in fp32 only"):
        big._get_buffers(1, 2, 3, False)  # (what rollout() allocates first)
    given = WarpEnsembleDynamics(paper_ensemble(task.name, "cpu"), task, tiling=rollout.TileConfig(16, 16, 128))
    assert given.tiling_choice(1, 200)[2] == "given"


def test_aot_compiles_the_tilings_auto_takes_on_the_named_gpu():
    """warmup --aot --gpu-name NAME: the table's tilings where it has them (walker B = 1 and 16 on an H200, in
    the register GEMM), the rule's elsewhere (fp16 was timed at B = 64 only); without a name the rule's only."""
    from warpmb import warmup
    _, got = warmup.aot_rollouts("walker-walk", "det", warmup.AotTarget(gpu_name="NVIDIA H200"), [None], [1, 16],
                                 ["fp32", "fp16"])
    assert [str(t) for t in got] == ["8x32x256-register", "64x32x256-register", "8x32x256-fp16", "64x32x256-fp16"]
    _, got = warmup.aot_rollouts("walker-walk", "det", warmup.AotTarget(), [None], [1], ["fp32"])
    assert [str(t) for t in got] == ["8x32x256"]


def test_warmup_refuses_a_tiling_that_does_not_fit_and_names_those_that_do(capsys):
    from warpmb import warmup
    with pytest.raises(SystemExit) as e:
        warmup.main(["--device", "cpu", "--tasks", "walker-walk", "--models", "stoch", "--no-true",
                     "--tiling", "64,128,256"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert ("--tiling 64x128x256 at fp32: walker-walk's stoch block needs 634432 bytes of shared memory, above the "
            "262144 per block of CPU" in err and "; these fit: 32x16x256, 16x16x256, 8x16x256, 4x16x256" in err)
