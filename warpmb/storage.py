"""Atomic result files and the provenance every result records (versions, settings hash)."""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import sys
import tempfile
import zipfile
from collections.abc import Callable, Iterator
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


def current_umask() -> int:
    """The process's file mode creation mask (read without changing it where /proc tells it)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # (elsewhere: set and restore it)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write) -> None:
    """Calls ``write(f)`` on a temporary binary file beside ``path`` and renames it into place, so a reader
    sees the old file or the whole new one, never a part (fsync before the rename). The file gets the
    mode ``open()`` would give it, 0666 less the umask (mkstemp's own 0600 would make a store on a
    shared disk unreadable to everyone else)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


DAMAGE_ERRORS: tuple[type[BaseException], ...] = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile)
"""What reading a truncated, corrupt or foreign result file raises (numpy, json, torch via
warpmb.checkpoints): such a file counts as missing where it can be made again (``set_aside``)."""


def describe(error: BaseException) -> str:
    """``Type: the first line of its message`` (torch's and numpy's messages run over several lines)."""
    first = next((line.strip() for line in str(error).splitlines() if line.strip()), "")
    return f"{type(error).__name__}: {first}" if first else type(error).__name__


def set_aside(path: Path, error: BaseException | str | None = None) -> Path:
    """Moves a damaged file of a resumable folder out of the way (``NAME.damaged``, ``NAME.damaged.1``, ...)
    with a warning naming it, so that the run makes it again and the damaged bytes stay for a look.
    Returns where it went."""
    path = Path(path)
    target = path.with_name(path.name + ".damaged")
    n = 0
    while target.exists():
        n += 1
        target = path.with_name(f"{path.name}.damaged.{n}")
    os.replace(path, target)
    why = "" if error is None else f" ({error if isinstance(error, str) else describe(error)})"
    print(f"warpmb: warning: {path} is damaged{why}; moved aside to {target.name}, making it again",
          file=sys.stderr)
    return target


def read_or_set_aside(path: Path, read: Callable[[Path], Any]) -> Any:
    """``read(path)``; None where there is no file, and where it is damaged (one of DAMAGE_ERRORS; the
    file is then moved aside, ``set_aside``)."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        return read(path)
    except FileNotFoundError:
        return None
    except DAMAGE_ERRORS as e:
        set_aside(path, e)
        return None


def read_input(path: Path, read: Callable[[Path], Any], what: str) -> Any:
    """``read(path)`` of a file the user gave (``what``: its flag or role), which a run cannot make again: a
    missing or damaged one is a ValueError naming it (exit code 2 at the entry points)."""
    try:
        return read(Path(path))
    except FileNotFoundError:
        raise ValueError(f"{what} {path}: no such file") from None
    except DAMAGE_ERRORS as e:
        if isinstance(e, ValueError) and str(path) in str(e):
            raise ValueError(f"{what}: {e}") from e  # (the reader's own message names the file)
        raise ValueError(f"{what} {path} is damaged or not of its kind ({describe(e)})") from e


def check_out_folder(path: Path, flag: str = "--out") -> None:
    """ValueError unless ``path`` is a folder or can become one (exit code 2 at the entry points)."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                raise ValueError(f"{flag} {path}: {p} is a file, not a folder")
            if not os.access(p, os.W_OK | os.X_OK):
                raise ValueError(f"{flag} {path}: {p} is not writable")
            return


class IdentityMismatch(ValueError):
    """A resumable folder holds the results of a run whose identity differs from this one's."""


IDENTITY_FILE = "identity.json"


def flat_items(d: dict, prefix: str = "") -> dict[str, Any]:
    """{"a.b": v} for the nested dict {"a": {"b": v}}."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(flat_items(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def identity_differences(old: dict, new: dict) -> list[str]:
    """The fields (dotted for nested ones) where two identities differ, each as "FIELD X there, Y now"."""
    a, b = flat_items(json.loads(json.dumps(old, default=str))), flat_items(json.loads(json.dumps(new, default=str)))
    return [f"{k} {a.get(k, '(unset)')!s} there, {b.get(k, '(unset)')!s} now"
            for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def read_identity(folder: Path) -> dict | None:
    """The identity recorded in ``folder`` (``IDENTITY_FILE``), None where there is none (a damaged
    identity file is moved aside: the folder's files are then judged by what they record themselves)."""
    def read(p: Path) -> dict:
        d = json.loads(p.read_text())
        if not isinstance(d, dict) or not isinstance(d.get("identity"), dict):
            raise ValueError("not an identity file")
        return d["identity"]
    return read_or_set_aside(Path(folder) / IDENTITY_FILE, read)


def check_identity(folder: Path, identity: dict, *, old: dict | None, what: str, overwrite: bool) -> bool:
    """Compares this run's ``identity`` with ``old``, the one of the results already in ``folder`` (None:
    no results there). Raises IdentityMismatch naming the differing fields and the folder unless
    ``overwrite``; returns whether the folder's results must be discarded (they differ and overwrite is on)."""
    if old is None:
        return False
    diff = identity_differences(old, identity)
    if not diff:
        return False
    if overwrite:
        print(f"warpmb: --overwrite: {folder} held {what} of another run ({'; '.join(diff)}); making them again",
              file=sys.stderr)
        return True
    raise IdentityMismatch(f"{folder} holds {what} of another run: {'; '.join(diff)}; pass --overwrite to replace "
                           "them, or choose another folder")


def write_identity(folder: Path, identity: dict) -> None:
    """Records ``identity`` in ``folder`` (``IDENTITY_FILE``)."""
    write_json(Path(folder) / IDENTITY_FILE, dict(identity=identity, settings_hash=settings_hash(identity)))


RUN_ID = f"{os.getpid()}-{os.urandom(4).hex()}"
"""This process's run: the files a run writes carry it, so a resumed result can tell its runs' wall times apart."""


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
