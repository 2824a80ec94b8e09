"""The results store of the ablation runner: one JSON record per job and checkpoint.

Layout of a store folder ``DIR``::

    DIR/records/<experiment>/<job id>/<checkpoint>.json   one record per evaluated checkpoint
    DIR/data/<task>-<scale>-seed<k>/                       datasets the runner collected (shared)
    DIR/models/<task>-<model>-<hash>/model.pt (+ .u<N>.pt)  trained models and their snapshots (shared)
    DIR/evals/<task>-<hash>/<checkpoint>/                   evaluate's summary.json and episode files
    DIR/logs/<experiment>/<job id>.log                      what each job printed
    DIR/locks/                                              lock files of shared pieces

A checkpoint is ``u<updates>`` (8 digits) for a learned model and ``true`` for the simulator. A
record holds the job's settings and their hash (``job_hash``), the metrics of evaluate's
summary.json, the package versions, the device and timings; it is written atomically
(``warpmb.storage.write_json``). A job is done when its final record exists with the job's hash.

A published study (``results/<study>/``, warpmb.published) holds its records as ``records.jsonl``
instead, one compact record a line (the fields the report draws from); ``read_records`` reads both.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from . import storage

RECORD_FORMAT = "warpmb.ablate.record/1"
RECORDS_FILE = "records.jsonl"
"""A published study's records, one JSON object a line."""


def checkpoint_name(updates: int | None) -> str:
    """``u<updates>`` for a learned model's snapshot, ``true`` for the simulator (updates None)."""
    return "true" if updates is None else f"u{updates:08d}"


class Store:
    """A results store rooted at ``root`` (see the module docstring for the layout)."""

    def __init__(self, root: Path | str):
        self.root = Path(root)

    def record_path(self, experiment: str, job_id: str, checkpoint: str) -> Path:
        return self.root / "records" / experiment / job_id / f"{checkpoint}.json"

    def log_path(self, experiment: str, job_id: str) -> Path:
        return self.root / "logs" / experiment / f"{job_id}.log"

    def lock_path(self, name: str) -> Path:
        return self.root / "locks" / f"{name}.lock"

    def read(self, experiment: str, job_id: str, checkpoint: str) -> dict | None:
        """The record, or None where there is none. A damaged one (not JSON, or not a record) counts as none
        and is moved aside (storage.set_aside), so the job writes it again."""
        return storage.read_or_set_aside(self.record_path(experiment, job_id, checkpoint), _read_record)

    def has(self, experiment: str, job_id: str, checkpoint: str, job_hash: str) -> bool:
        """Whether the checkpoint's record exists and belongs to a job with ``job_hash``."""
        rec = self.read(experiment, job_id, checkpoint)
        return rec is not None and rec.get("job_hash") == job_hash

    def write(self, record: dict[str, Any]) -> Path:
        """Writes ``record`` (needs experiment, job_id, checkpoint, job_hash) atomically; returns its path."""
        for k in ("experiment", "job_id", "checkpoint", "job_hash"):
            if k not in record:
                raise ValueError(f"a record needs {k!r}")
        path = self.record_path(record["experiment"], record["job_id"], record["checkpoint"])
        storage.write_json(path, dict(record, format=RECORD_FORMAT))
        return path

    def records(self, experiment: str | None = None) -> Iterator[dict]:
        """Every readable record (of ``experiment``, or of all), in path order."""
        base = self.root / "records" / (experiment or "")
        for path in sorted(base.glob("**/*.json")):
            try:
                yield _read_record(path)
            except FileNotFoundError:
                continue
            except (ValueError, OSError) as e:  # (read-only here: the run that owns it moves it aside)
                print(f"warpmb: warning: {path} is damaged ({e}); left out", file=sys.stderr)

    def experiments(self) -> list[str]:
        """Names of the experiments with records."""
        base = self.root / "records"
        return sorted(p.name for p in base.iterdir() if p.is_dir()) if base.is_dir() else []


def _read_record(path: Path) -> dict:
    rec = json.loads(Path(path).read_text())
    if not isinstance(rec, dict) or rec.get("format") != RECORD_FORMAT:
        raise ValueError(f"not a {RECORD_FORMAT} record")
    return rec


def is_records_folder(root: Path | str) -> bool:
    """Whether ``root`` is a store (``root/records/``) or a published study (``root/records.jsonl``)."""
    root = Path(root)
    return (root / "records").is_dir() or (root / RECORDS_FILE).is_file()


def read_records(root: Path | str) -> list[dict]:
    """The records of a store, or of a published study folder (its ``records.jsonl``, in file order)."""
    root = Path(root)
    path = root / RECORDS_FILE
    if not path.is_file():
        return list(Store(root).records())
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{n} is not a JSON record: {e}") from e
            hist = rec.get("reward_discrepancy_hist")
            if hist and "edges" not in hist:  # published: equal bins over "range"
                lo, hi = hist["range"]
                n_bins = len(hist["counts"])
                hist["edges"] = [round(lo + (hi - lo) * i / n_bins, 12) for i in range(n_bins + 1)]
            records.append(rec)
    return records
