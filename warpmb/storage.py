"""Atomic result files and the provenance every result records (versions, settings hash)."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

_PACKAGES = ("warpmb", "warp-lang", "mujoco", "mujoco-warp", "dm-control", "torch", "numpy")


def versions() -> dict[str, str]:
    """Installed versions of the packages a result depends on."""
    from . import __version__

    out = {}
    for p in _PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = __version__ if p == "warpmb" else "not installed"  # warpmb may run from a source tree
    return out


def settings_hash(settings: dict[str, Any]) -> str:
    """A short, stable hash of JSON-serialisable settings."""
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def settings_dict(cfg: Any, added_later: tuple[str, ...] = ()) -> dict[str, Any]:
    """``dataclasses.asdict(cfg)`` for settings hashes, without the fields named in ``added_later``
    while they hold their default: an option added after results were stored leaves those results'
    hashes (and checkpoints) as they were wherever it is not used."""
    d = dataclasses.asdict(cfg)
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    for name in added_later:
        if d[name] == defaults[name]:
            del d[name]
    return d


def atomic_write(path: Path, write) -> None:
    """Calls ``write(f)`` on a temporary binary file beside ``path`` and renames it into place, so a reader
    sees the old file or the whole new one, never a part (fsync before the rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any) -> None:
    """Writes ``obj`` as JSON to ``path`` atomically (a reader never sees a partial file)."""
    atomic_write(path, lambda f: f.write(json.dumps(obj, indent=2, default=_jsonable).encode()))


def write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def save_torch(path: Path, obj: Any) -> None:
    """``torch.save(obj)`` to ``path`` atomically."""
    import torch
    atomic_write(path, lambda f: torch.save(obj, f))


def save_npz(path: Path, **arrays: Any) -> None:
    """``np.savez_compressed`` to ``path`` atomically."""
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` (flock: released when the holder exits, also when it is killed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
