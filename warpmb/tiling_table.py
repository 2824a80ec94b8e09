"""Measured tiling tables: the fused rollout's fastest tiling (or the per-step fallback) per network,
precision and batch, read from ``python -m warpmb.bench`` runs, for ``tiling="auto"`` to pick from.

A table belongs to one GPU (its ``device_name``, as bench records it) and lists measurements: the
network (network_key), the matmul precision, the sequences per ensemble member (B x particles in the
paper's fixed member mode), the build the kernel ran with (GEMM, weight staging rows, blocks per SM
of the register cap: TileConfig's gemm, stage_rows, min_blocks), the tiling ("64x32x256",
"32x32x256-register" for the register GEMM, or "fallback") and the median latency of the planning
step. ``choose`` is deterministic: among the entries of this network, precision and the current build
-- whose GEMM may be the register GEMM too while ``WARPMB_GEMM`` is ``auto`` -- the batch nearest the
asked one by ratio (within MAX_BATCH_RATIO; a tie goes to the smaller batch) where at least two
tilings were compared, then the fastest of that batch (a tie goes to the name that sorts first). So
``auto`` takes the fastest measured path per network and batch: a tiling of the scalar (or cuBLASDx)
GEMM, one of the register GEMM, or the per-step fallback. Where no entry applies, ``auto`` keeps
kernels.rollout.auto_tiling's rule.

The tables shipped with warpmb are ``warpmb/tiling_tables/*.json``; ``python -m warpmb.tiling_table
BENCH_JSON ... --out FILE`` writes one from bench runs of a single GPU (their records of learned/warp
and learned/warp-graph, the paper's deterministic networks). Shapes: E members, D + A network inputs,
H hidden width, L hidden layers.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import re
import sys
from pathlib import Path

from . import storage

TABLES_DIR = Path(__file__).resolve().parent / "tiling_tables"
"""Where warpmb's own tables live: one JSON file per GPU."""

FALLBACK = "fallback"
"""An entry's tiling when the per-step fallback ran (it was measured fastest, or nothing else fit)."""

MAX_BATCH_RATIO = 2.0
"""A measured batch stands for asked ones within this factor of it (the blocks per SM change past it)."""


def network_key(ensemble_size: int, obs_dim: int, act_dim: int, hidden_widths, gaussian: bool) -> str:
    """"E5-31-256x3-det": what the fused rollout's speed depends on in a network."""
    widths = tuple(hidden_widths)
    width = f"{widths[0]}x{len(widths)}" if len(set(widths)) == 1 else "-".join(map(str, widths))
    return f"E{ensemble_size}-{obs_dim + act_dim}-{width}-{'gauss' if gaussian else 'det'}"


def params_key(params) -> str:
    """network_key of kernels.ensemble_mlp.EnsembleMLPParams."""
    return network_key(params.ensemble_size, params.obs_dim, params.act_dim, params.hidden_widths, params.gaussian)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One measurement: ``tiling`` ran a planning step of ``network`` at ``precision`` with
    ``seqs_per_member`` sequences per member in ``latency_ms``, built with ``gemm``, ``stage_rows`` and
    ``min_blocks``."""

    network: str
    precision: str
    seqs_per_member: int
    tiling: str
    latency_ms: float
    gemm: str
    stage_rows: int
    min_blocks: int


@dataclasses.dataclass(frozen=True)
class TilingTable:
    """The entries measured on the GPU named ``device_name``; ``sources``: the bench runs they come from."""

    device_name: str
    entries: tuple[Entry, ...]
    sources: tuple[str, ...] = ()

    def choose(self, network: str, precision: str, seqs_per_member: int, build: tuple[str, int, int],
               also_register: bool = False) -> str | None:
        """The tiling text (or FALLBACK) to run ``network`` at ``precision`` with ``seqs_per_member``
        sequences per member under ``build`` = (gemm, stage_rows, min_blocks), or with the register
        GEMM (same stage_rows and min_blocks) when ``also_register``; None: no entry applies."""
        gemms = {build[0], "register"} if also_register else {build[0]}
        cands = [e for e in self.entries
                 if (e.network, e.precision, e.stage_rows, e.min_blocks) == (network, precision, *build[1:])
                 and e.gemm in gemms]
        compared = sorted(s for s in {e.seqs_per_member for e in cands}
                          if len({e.tiling for e in cands if e.seqs_per_member == s}) >= 2
                          and abs(math.log(s / seqs_per_member)) <= math.log(MAX_BATCH_RATIO) + 1e-12)
        if not compared:
            return None
        near = min(compared, key=lambda s: (abs(math.log(s / seqs_per_member)), s))
        best = min((e for e in cands if e.seqs_per_member == near), key=lambda e: (e.latency_ms, e.tiling))
        return best.tiling

    def to_dict(self) -> dict:
        return dict(device_name=self.device_name, sources=list(self.sources),
                    entries=[dataclasses.asdict(e) for e in sorted(self.entries, key=_entry_order)])

    @classmethod
    def from_dict(cls, d: dict) -> "TilingTable":
        return cls(d["device_name"], tuple(Entry(**e) for e in d["entries"]), tuple(d.get("sources", ())))


def _entry_order(e: Entry):
    return e.network, e.precision, e.seqs_per_member, e.latency_ms, e.tiling


def _slug(device_name: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", device_name).strip("-").lower()


def table_path(device_name: str, folder: Path = TABLES_DIR) -> Path:
    """Where the table of the GPU named ``device_name`` lies in ``folder``."""
    return folder / f"{_slug(device_name)}.json"


@functools.lru_cache(maxsize=16)
def load_table(device_name: str, folder: Path = TABLES_DIR) -> TilingTable | None:
    """The table of the GPU named ``device_name`` in ``folder``, None without one."""
    path = table_path(device_name, folder)
    if not path.is_file():
        return None
    table = TilingTable.from_dict(json.loads(path.read_text()))
    if table.device_name != device_name:
        raise ValueError(f"{path} holds the table of {table.device_name!r}, not {device_name!r}")
    return table


def table_tiling(params, seqs_per_member: int, precision: str, device_name: str,
                 limit_bytes: int | None = None, allow_fallback: bool = True):
    """What the table of the GPU named ``device_name`` picks for ``params`` (EnsembleMLPParams) at
    ``precision`` with ``seqs_per_member`` sequences per member under today's build: (TileConfig, path,
    source) with path "auto" or, where the fallback was measured fastest and ``allow_fallback``,
    "fallback" (the TileConfig then unused); None where no entry applies or its tiling does not fit
    ``limit_bytes`` (default: params.device's shared memory per block)."""
    from .kernels import rollout
    table = load_table(device_name)
    if table is None:
        return None
    text = table.choose(params_key(params), precision, seqs_per_member, current_build(precision),
                        also_register=rollout.TileConfig(precision=precision).gemm == "auto")
    source = f"table {table_path(table.device_name).name}"
    if text == FALLBACK:
        return (rollout.TileConfig(precision=precision), "fallback", source) if allow_fallback else None
    if text is None:
        return None
    tl = dataclasses.replace(rollout.TileConfig.parse(text), precision=precision)  # ("-register": that GEMM)
    try:
        rollout.check_rollout_tiled(params, tl, limit_bytes)
    except ValueError:
        return None  # (measured with other limits: the rule's choice fits)
    return tl, "auto", source


def fitting_tilings_text(params, tiling, limit_bytes: int | None = None) -> str:
    """kernels.rollout.tilings_that_fit of ``tiling`` as --tiling takes them ("32x32x256, 16x32x256", no
    precision suffix), or "none": what an error offers instead of a tiling that does not fit."""
    from .kernels import rollout
    return ", ".join(str(dataclasses.replace(f, precision="fp32"))
                     for f in rollout.tilings_that_fit(params, tiling, limit_bytes)) or "none"


def check_tilings_fit(tasks: list[str], kinds: list[str], tilings: list, precisions: list[str], device) -> None:
    """ValueError naming the task, network, tiling and precision whose block of the fused rollout (the
    paper's ``kinds`` networks, "det" / "stoch") does not fit ``device``'s (torch device) shared memory
    per block, and the tilings that do (as --tiling takes them); or that the tiled rollout cannot run
    for another reason (kernels.rollout.check_rollout_tiled: a chunk that does not divide the width, the
    register GEMM's limits), with that reason. A given tiling never falls back to the per-step path."""
    import warp as wp

    from . import kernels
    from .devices import device_name
    from .ensemble import paper_ensemble
    from .kernels import ensemble_mlp, rollout
    if not tilings:
        return
    kernels.init_warp()
    wp_device = wp.get_device("cpu" if device.type == "cpu" else f"cuda:{device.index or 0}")
    limit = ensemble_mlp.shared_limit_bytes(wp_device)
    for t in tasks:
        for kind in kinds:
            params = ensemble_mlp.params_from_torch(paper_ensemble(t, "cpu", kind))
            for tl in tilings:
                for pr in precisions:
                    cand = dataclasses.replace(tl, precision=pr)
                    need = rollout.rollout_shared_bytes(params, cand)
                    if need > limit:
                        fits = fitting_tilings_text(params, cand, limit)
                        raise ValueError(f"--tiling {tl} at {pr}: {t}'s {kind} block needs {need} bytes of shared "
                                         f"memory, above the {limit} per block of {device_name(device)}; these fit: "
                                         f"{fits}")
                    try:
                        rollout.check_rollout_tiled(params, cand, limit)
                    except ValueError as e:
                        raise ValueError(f"--tiling {tl} at {pr}: {t}'s {kind} network cannot run it: {e}") from None


def current_build(precision: str) -> tuple[str, int, int]:
    """(GEMM, weight staging rows, blocks per SM) a TileConfig made now at ``precision`` compiles with."""
    from .kernels import rollout
    tc = rollout.TileConfig(precision=precision)
    return rollout.gemm_for(precision, tc.gemm), tc.stage_rows, tc.min_blocks


def _record_gemm(header_gemm: str | None, precision: str) -> str:
    """The GEMM a bench record at ``precision`` ran with, from its header's ``gemm``: "auto (fp32 scalar,
    tf32 mathdx, ...)" since 2026-12-22, the WARPMB_GEMM value ("scalar", "mathdx", "auto") before."""
    from .kernels import rollout
    text = header_gemm or "mathdx"  # (headers before the field: cuBLASDx was Warp's only GEMM then)
    m = re.search(rf"\b{precision} (scalar|mathdx)\b", text)
    if m:
        return m.group(1)
    return rollout.gemm_for(precision, text.split()[0])


def from_bench(paths: list[Path]) -> TilingTable:
    """A table of the learned/warp and learned/warp-graph records of bench runs of one GPU (each a
    bench.json); ValueError when they name several GPUs or hold no such record."""
    from .ensemble import paper_ensemble
    from .kernels import ensemble_mlp, rollout
    entries, names = [], set()
    for path in paths:
        run = json.loads(Path(path).read_text())
        names.add(run["device_name"])
        for r in run["records"]:
            if r["impl"] not in ("learned/warp", "learned/warp-graph") or not r.get("tiling"):
                continue
            key = params_key(ensemble_mlp.params_from_torch(paper_ensemble(r["task"], "cpu", r.get("model") or "det")))
            precision = r.get("precision", "fp32")
            gemm = _record_gemm(run.get("gemm"), precision)
            if r.get("tiled") is False:
                tiling = FALLBACK
            else:
                text = r["tiling"].removeprefix("auto:")
                if "-register" in text:  # (the name says it, whatever WARPMB_GEMM is now)
                    gemm = "register"
                tl = dataclasses.replace(rollout.TileConfig.parse(text), precision="fp32",
                                         gemm="register" if gemm == "register" else "scalar")
                tiling = str(tl)  # "64x32x256", or "32x32x256-register"
            entries.append(Entry(key, precision, r["n_envs"] * r["n_particles"], tiling, float(r["latency_ms"]), gemm,
                                 int(run.get("stage_rows", 0)), int(run.get("min_blocks", 1))))
    if len(names) != 1:
        raise ValueError(f"the bench runs name {len(names)} GPUs ({', '.join(sorted(names))}); a table is one GPU's")
    if not entries:
        raise ValueError("the bench runs hold no learned/warp or learned/warp-graph record")
    best: dict[tuple, Entry] = {}  # one entry per (network, precision, batch, build, tiling): the fastest
    for e in entries:
        k = (e.network, e.precision, e.seqs_per_member, e.gemm, e.stage_rows, e.min_blocks, e.tiling)
        if k not in best or e.latency_ms < best[k].latency_ms:
            best[k] = e
    return TilingTable(names.pop(), tuple(sorted(best.values(), key=_entry_order)), tuple(str(p) for p in paths))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m warpmb.tiling_table", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bench", nargs="+", type=Path, help="bench.json files of one GPU")
    p.add_argument("--out", type=Path, default=None,
                   help="the table to write (default: warpmb's own for that GPU, in warpmb/tiling_tables/)")
    args = p.parse_args(argv)
    try:
        for f in args.bench:
            if not f.is_file():
                raise ValueError(f"{f} is not a file (give bench.json files)")
        table = from_bench(args.bench)
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        p.error(str(e))
    out = args.out or table_path(table.device_name)
    storage.write_json(out, table.to_dict())
    print(f"warpmb tiling_table: {len(table.entries)} entries of {table.device_name} -> {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
