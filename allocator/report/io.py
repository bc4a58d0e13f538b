"""Atomic output: a file is either the old version or the complete new one, never half."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import signal
import stat
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from allocator.errors import AllocatorError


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


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back while the block runs; they arrive when it ends.

    Used around the few renames that move a finished folder into place, so an interrupt
    lands before them (nothing changed) or after them (all changed), never between. The
    Python-level handlers are swapped for a recorder (a thread mask would not do: the
    kernel hands a process signal to any thread that does not block it), and a recorded
    signal is raised again, to the restored handler, when the block ends.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.signal(s, lambda signum, frame: pending.append(signum)) for s in held}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if pending:
            signal.raise_signal(pending[0])


def _check_targets(out: Path, targets: list[Path]) -> None:
    """Refuse, before anything moves, what would stop a move: a folder where a new file must
    go, or something other than a folder where a folder of new files must be."""
    for dst in targets:
        if dst.is_dir() and not dst.is_symlink():
            raise IsADirectoryError(errno.EISDIR, "a folder is where a new file must go", str(dst))
        for d in dst.parents:
            if d == out or not d.is_relative_to(out):
                break
            if os.path.lexists(d) and not d.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "a file is where a folder of new files must be", str(d))


def _keep_copy(path: Path, copy: Path) -> Path | None:
    """A copy of ``path`` (a hard link to it, a symbolic link itself, or a copy of a regular
    file) at ``copy``; None when none can be made (the caller then moves the file itself
    aside)."""
    try:
        os.link(path, copy, follow_symlinks=False)
        return copy
    except OSError:
        pass
    try:
        if path.is_symlink():
            os.symlink(os.readlink(path), copy)
            return copy
        if path.is_file():
            shutil.copy2(path, copy)
            return copy
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(copy)
    return None


def _same_device(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` lie on one file system (False when either cannot be read)."""
    try:
        return os.stat(a).st_dev == os.stat(b).st_dev
    except OSError:
        return False


def _prune_empty(folder: Path) -> None:
    """Remove the empty folders below ``folder`` (deepest first)."""
    for d in sorted((p for p in folder.rglob("*") if p.is_dir() and not p.is_symlink()),
                    key=lambda p: len(p.parts), reverse=True):
        with contextlib.suppress(OSError):
            d.rmdir()


class OutputFolderError(AllocatorError):
    """The output folder cannot be written: one line naming it."""


def _existing_ancestor(path: Path) -> Path:
    for p in (path, *path.parents):
        if p.exists():
            return p
    return Path(".")


class StagedFolder:
    """Build a set of output files in a hidden sibling of ``out``; move them in on success.

    ``with StagedFolder(out) as stage:`` gives the staging folder to write into. It lies
    beside ``out`` (on the same file system, so moves are renames). When the block ends
    normally a new ``out`` is the staging folder renamed, in one step; an existing ``out``
    receives every new file by an atomic rename, ``last`` (the report) last, with
    interrupts held back until the moves are done; files of ``out`` the run did not write
    are left alone, and when a move fails the files moved before it are put back (should
    that fail too, their old contents stay in a ``.previous-`` folder beside ``out``, under
    their own names, and the error says where). When the block raises (an error, Ctrl-C,
    SIGTERM) the staging folder is removed and ``out`` is exactly as it was.

    Raises
    ------
    OutputFolderError
        When ``out`` is an existing file, or the folder cannot be created or written.
    """

    def __init__(self, out: str | Path, *, last: str = "report.md") -> None:
        self.out = Path(out)
        self.last = last
        self.path: Path | None = None
        self._keep: Path | None = None  # where replaced files wait while the moves run

    def _fail(self, what: str) -> OutputFolderError:
        return OutputFolderError(f"output folder {str(self.out)!r}: {what}")

    def __enter__(self) -> Path:
        if not str(self.out).strip():
            raise self._fail("found an empty path; allowed: a folder to create or to update")
        if self.out.exists() and not self.out.is_dir():
            raise self._fail("found an existing file; allowed: a folder to create or to update")
        if self.out.is_symlink() and not self.out.exists():
            # Checked here, before the run: the first move would fail only after all the work.
            raise self._fail("found a symbolic link that leads nowhere; allowed: a folder to create or to update")
        home = self.out if self.out.is_dir() else _existing_ancestor(self.out.parent)
        if not home.is_dir():
            raise self._fail(f"found {str(home)!r} in its path, which is not a folder; allowed: a folder to create or to update")
        # Beside out (or in its nearest existing ancestor): renames stay on one file system.
        where = self.out.parent if self.out.parent.is_dir() else home
        places = [where]
        if self.out.is_dir():
            # The new files go into the folder out leads to (through a link, or a mount
            # point), so they are staged on that folder's file system: beside out if that
            # is the same one, else beside the folder, else inside it (a link to another
            # file system had failed with 'Invalid cross-device link').
            real = Path(os.path.realpath(self.out))
            places = [p for p in (where, real.parent) if _same_device(p, real)] + [real]
        for place in places:
            try:
                self.path = Path(tempfile.mkdtemp(prefix=f".{self.out.name or 'out'}.staging-", dir=place))
                break
            except OSError as exc:
                error, where = exc, place
        else:
            raise self._fail(f"cannot be written in {str(where)!r} ({error.strerror or error})") from None
        return self.path

    def __exit__(self, exc_type, exc, tb) -> None:
        assert self.path is not None  # set by __enter__
        try:
            if exc_type is None:
                with signals_deferred():
                    self._commit()
        except OSError as exc:
            raise self._fail(f"cannot be written ({exc.strerror or exc}{self._where(exc)})") from None
        finally:
            shutil.rmtree(self.path, ignore_errors=True)

    def _where(self, exc: OSError) -> str:
        """``": <path>"`` of the failed write, as a path in ``out`` rather than in the stage."""
        name = getattr(exc, "filename2", None) or exc.filename
        if not name:
            return ""
        path = Path(os.fsdecode(name))
        for inner in (self.path, self._keep):
            if inner is not None and path.is_relative_to(inner):
                path = self.out / path.relative_to(inner)
                break
        return f": {str(path)!r}"

    def _commit(self) -> None:
        assert self.path is not None
        mask = os.umask(0)
        os.umask(mask)
        files = sorted(p for p in self.path.rglob("*") if p.is_file())
        for src in files:
            os.chmod(src, 0o666 & ~mask)  # mkstemp files are 0600: give them the umask's mode
        for d in [self.path, *(p for p in self.path.rglob("*") if p.is_dir())]:
            os.chmod(d, 0o777 & ~mask)
        if not self.out.exists():
            self.out.parent.mkdir(parents=True, exist_ok=True)
            os.rename(self.path, self.out)
            return
        files.sort(key=lambda p: p.name == self.last)
        targets = [(src, self.out / src.relative_to(self.path)) for src in files]
        _check_targets(self.out, [dst for _, dst in targets])
        # Each file moves in by one atomic rename. What it replaces is kept, under its own
        # name in `keep`, until every move has succeeded, so that a move that fails half-way
        # (a full disk, a file system that refuses) puts back the files moved before it.
        # The copies (hard links, or copies) are all made before anything moves; a file of
        # which neither can be made is moved aside in its turn instead, which needs no space.
        keep = self._keep = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.previous-", dir=self.path.parent))
        spots = {dst: keep / dst.relative_to(self.out) for _, dst in targets if os.path.lexists(dst)}
        copied: set[Path] = set()
        moved: list[tuple[Path, Path | None]] = []  # (destination, where its old file is kept)
        made: list[Path] = []
        lost: list[Path] = []
        try:
            for dst, spot in spots.items():
                spot.parent.mkdir(parents=True, exist_ok=True)
                if _keep_copy(dst, spot) is not None:
                    copied.add(dst)
            for src, dst in targets:
                for d in reversed([dst.parent, *dst.parent.parents]):
                    if not os.path.lexists(d) and d.is_relative_to(self.out):
                        d.mkdir()
                        made.append(d)
                spot = spots.get(dst)
                aside = spot is not None and dst not in copied
                if aside:
                    os.rename(dst, spot)  # no copy: the old file itself waits in `keep`
                    moved.append((dst, spot))  # to go back even if the move below fails
                os.replace(src, dst)
                if not aside:
                    moved.append((dst, spot))
        except OSError as exc:
            stuck = []
            for dst, spot in reversed(moved):
                try:
                    if spot is not None:
                        os.replace(spot, dst)
                    elif os.path.lexists(dst):
                        os.unlink(dst)
                except OSError:
                    (lost if spot is not None else stuck).append(dst)
            for d in reversed(made):
                with contextlib.suppress(OSError):
                    d.rmdir()
            if lost or stuck:
                # `keep` is left holding the old files that are not back, and only those.
                for dst, spot in spots.items():
                    if dst not in lost:
                        with contextlib.suppress(OSError):
                            spot.unlink()
                _prune_empty(keep)
                text = f"cannot be written ({exc.strerror or exc}{self._where(exc)})"
                if lost:
                    text += (f"; {len(lost)} file(s) it had already replaced could not be put back "
                             f"({', '.join(repr(str(p)) for p in lost)}): their old contents are in "
                             f"{str(keep)!r}, under the same names")
                if stuck:
                    text += (f"; {len(stuck)} new file(s) could not be removed again "
                             f"({', '.join(repr(str(p)) for p in stuck)})")
                raise self._fail(text) from None
            raise
        finally:
            if not lost:
                shutil.rmtree(keep, ignore_errors=True)
