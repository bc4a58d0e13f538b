"""Atomic output: a file is either the old version or the complete new one, never half."""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else str(v)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if hasattr(value, "to_dict"):
        return _jsonable(value.to_dict())
    return value


def to_json(data: Any) -> str:
    """JSON text of ``data``: numpy values converted, results via their ``to_dict()``."""
    return json.dumps(_jsonable(data), indent=2, sort_keys=False) + "\n"


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        # mkstemp makes 0600 files: give the result the old file's mode, or the umask's.
        try:
            mode = stat.S_IMODE(os.stat(path).st_mode)
        except FileNotFoundError:
            mask = os.umask(0)
            os.umask(mask)
            mode = 0o666 & ~mask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def write_json(path: str | Path, data: Any) -> Path:
    """Write ``data`` as JSON atomically."""
    return write_text(path, to_json(data))


def save_figure(fig: Any, path: str | Path, **kwargs: Any) -> Path:
    """Save a matplotlib figure atomically (PNG unless the suffix says otherwise)."""
    path = Path(path)
    fmt = (path.suffix.lstrip(".") or "png")
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, **kwargs))


class StagedFolder:
    """Build a set of output files in a hidden folder beside ``out``; move them in on success.

    ``with StagedFolder(out) as stage:`` gives the staging path to write into. When the block
    ends normally every file is moved into ``out`` (each by an atomic rename, the report
    file last, so a reader never finds a new report beside old figures); when it raises,
    the staging folder is removed and ``out`` is left exactly as it was.
    """

    def __init__(self, out: str | Path, *, last: str = "report.md") -> None:
        self.out = Path(out)
        self.last = last
        self.path: Path | None = None

    def __enter__(self) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=".staging-", dir=self.out))
        return self.path

    def __exit__(self, exc_type, exc, tb) -> None:
        import shutil

        assert self.path is not None  # set by __enter__
        try:
            if exc_type is None:
                files = sorted(p for p in self.path.rglob("*") if p.is_file())
                files.sort(key=lambda p: p.name == self.last)
                mask = os.umask(0)
                os.umask(mask)
                for src in files:
                    dst = self.out / src.relative_to(self.path)
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    os.chmod(src, 0o666 & ~mask)
                    os.replace(src, dst)
        finally:
            shutil.rmtree(self.path, ignore_errors=True)
