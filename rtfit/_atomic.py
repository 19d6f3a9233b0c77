"""Atomic file output: the one writer behind every file rtfit makes.

A file is written under its own name inside a private temporary directory
beside its target (``.NAME.XXXXXXXX/NAME``), flushed to disk with ``fsync``,
and moved over the target with ``os.replace``; then the directory entry is
synced too. Readers see the old file or the new one, never a part of either.

* The file is created by its writer (OpenImageIO, Mitsuba, ``open``) in an
  empty directory, so it gets the mode the umask gives, ``0o666 & ~umask``,
  like any file a program creates; nothing is created with ``mkstemp``'s 0600.
* If the block raises (KeyboardInterrupt included) the temporary directory is
  removed and an existing target is left as it was.
* :func:`outputs` groups several files (an XML scene and its meshes, a
  comparison's images and report): nothing is moved into place until every
  one of them has been written, and then all are moved at once.
* :func:`abandon` removes everything still being written; the command line
  calls it when a signal ends the process (``rtfit.cli``).

A target that is a symbolic link is written through it: the file the link points
to is replaced (atomically, from a temporary directory beside it) and the link
stays, as the shell's ``>`` would leave it.

Errors are ``OSError`` with the target's path in ``filename``, as the caller
named it: never the hidden temporary file's (``No space left on device``
names ``out.exr``).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import pathlib
import shutil
import tempfile
import threading
from collections.abc import Iterator
from typing import Any

_lock = threading.Lock()  # guards _pending, _made, _abandoned and every commit
_pending: set[str] = set()  # temporary directories being written, in every thread
_made: list[pathlib.Path] = []  # directories created by groups not yet finished
_abandoned = False
_local = threading.local()  # the innermost open Outputs of this thread


def _fsync(path: str, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _rmdir(path: pathlib.Path) -> None:
    with contextlib.suppress(OSError):
        path.rmdir()  # only while empty


def written(path: str | os.PathLike[str]) -> pathlib.Path:
    """The file that writing ``path`` replaces: ``path`` itself, or for a symbolic link the
    file it points to (followed to the end, as the shell's ``>`` does; the link stays)."""
    path = pathlib.Path(path)
    if path.is_symlink():
        return pathlib.Path(os.path.realpath(path))
    return path


def _named(exc: OSError, tmp: pathlib.Path, path: pathlib.Path) -> OSError:
    """``exc`` about the user's ``path`` instead of its hidden temporary file ``tmp``."""
    hidden = (str(tmp), str(tmp.parent))
    if exc.errno is not None:
        filename = exc.filename
        if filename is None or os.fspath(filename) in hidden:
            filename = str(path)
        return OSError(exc.errno, exc.strerror, filename)
    text = str(exc)
    for h in hidden:
        text = text.replace(h, str(path))
    if text == str(exc):
        return exc
    try:
        return type(exc)(text)
    except TypeError:  # a subclass with another constructor
        return exc


def _rmtree(path: str) -> None:
    for _ in range(3):  # a writer in another thread may still create its file
        shutil.rmtree(path, ignore_errors=True)
        if not os.path.lexists(path):
            return


class Outputs:
    """Files and directories that appear together, or not at all (see :func:`outputs`)."""

    def __init__(self) -> None:
        self._staged: list[tuple[pathlib.Path, pathlib.Path]] = []  # (temporary, target)
        self._dirs: dict[pathlib.Path, str] = {}  # target directory -> temporary directory
        self._made: list[pathlib.Path] = []  # directories this group created

    def directory(self, path: str | os.PathLike[str]) -> pathlib.Path:
        """Create the directory ``path`` (and its parents) if needed; removed again on failure
        while still empty."""
        path = pathlib.Path(path)
        missing = []
        for p in (path, *path.parents):
            if p.is_dir():
                break
            missing.append(p)
        for p in reversed(missing):
            with _lock:
                if _abandoned:
                    raise KeyboardInterrupt
                try:
                    p.mkdir()
                except FileExistsError:
                    if not p.is_dir():
                        raise
                    continue
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot create the directory: {exc.strerror}",
                                  str(p)) from None
                self._made.append(p)
                _made.append(p)
        return path

    @contextlib.contextmanager
    def file(self, path: str | os.PathLike[str], suffix: str | None = None
             ) -> Iterator[pathlib.Path]:
        """A path to write; it replaces ``path`` when the whole group succeeds.

        The temporary file has ``path``'s name (followed by ``suffix``), so writers
        that choose a format by extension still work. The block must create it.
        """
        path = pathlib.Path(path)
        target = written(path)
        name = path.name if suffix is None else path.name + suffix
        tmp = pathlib.Path(self._temporary_dir(target)) / name
        try:
            yield tmp
        except OSError as exc:
            raise _named(exc, tmp, path) from None
        if _abandoned:
            raise KeyboardInterrupt
        if not tmp.is_file():
            raise OSError(errno.ENOENT, "the writer created no file", str(path))
        try:
            _fsync(str(tmp))
        except OSError as exc:
            raise _named(exc, tmp, path) from None
        self._staged = [(t, p) for t, p in self._staged if p != target] + [(tmp, target)]

    def _temporary_dir(self, path: pathlib.Path) -> str:
        parent = path.parent
        if parent not in self._dirs:
            with _lock:
                if _abandoned:
                    raise KeyboardInterrupt
                try:
                    d = tempfile.mkdtemp(prefix=f".{path.name}.", dir=parent)
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot write in its directory: {exc.strerror}",
                                  str(path)) from None
                _pending.add(d)
            self._dirs[parent] = d
        return self._dirs[parent]

    def _commit(self) -> None:
        with _lock:
            if _abandoned:
                raise KeyboardInterrupt
            for tmp, path in self._staged:
                try:
                    os.replace(tmp, path)
                except OSError as exc:
                    raise OSError(exc.errno, f"cannot replace {path}: {exc.strerror}",
                                  str(path)) from None
        for parent in {path.parent for _, path in self._staged}:
            with contextlib.suppress(OSError):  # not every file system syncs directories
                _fsync(str(parent), directory=True)

    def _cleanup(self, failed: bool) -> None:
        with _lock:
            for d in self._dirs.values():
                _rmtree(d)
                _pending.discard(d)
            for p in reversed(self._made):
                if failed:
                    _rmdir(p)
                if p in _made:  # abandon() may have taken it already
                    _made.remove(p)
        self._dirs.clear()
        self._staged.clear()
        self._made.clear()


@contextlib.contextmanager
def outputs() -> Iterator[Outputs]:
    """Group the files written in the block (by :func:`replacing` or ``Outputs.file``).

    Every file of the group replaces its target when the block ends without error, all
    at once (a signal cannot fall between two of them); if the block raises, none does,
    and the directories the group created are removed while empty. Groups nest: an inner
    group joins the outer one.
    """
    outer = getattr(_local, "group", None)
    if outer is not None:
        yield outer
        return
    group = _local.group = Outputs()
    try:
        yield group
        group._commit()
    except BaseException:
        group._cleanup(failed=True)
        raise
    finally:
        _local.group = None
    group._cleanup(failed=False)


@contextlib.contextmanager
def independent() -> Iterator[None]:
    """Files written in the block commit at its end, outside any open :func:`outputs` group.

    For files that later steps of the same group run or read (a compiled program).
    """
    outer = getattr(_local, "group", None)
    _local.group = None
    try:
        yield
    finally:
        _local.group = outer


@contextlib.contextmanager
def replacing(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[pathlib.Path]:
    """A temporary path whose file replaces ``path`` when the block succeeds.

    The temporary file keeps ``path``'s name (followed by ``suffix``), so writers
    that choose a format by extension still work. If the block raises (KeyboardInterrupt
    included) nothing is left behind and an existing ``path`` is untouched. Inside
    :func:`outputs` the file waits for the rest of its group.
    """
    with outputs() as group, group.file(path, suffix) as tmp:
        yield tmp


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | os.PathLike[str], data: Any, **options: Any) -> None:
    """Write ``data`` as indented JSON (and a final newline) to ``path`` atomically.

    ``options`` go to ``json.dumps`` (e.g. ``sort_keys``, ``allow_nan``).
    """
    write_text(path, json.dumps(data, indent=2, **options) + "\n")


def abandon() -> None:
    """Remove every file still being written and refuse new ones; for a process that ends.

    Commits already under way finish first, so each target is old or new, never missing.
    Directories created for unfinished groups are removed while empty.
    """
    global _abandoned
    if not _lock.acquire(timeout=5.0):
        return  # a commit hangs (a dead network file system); leave its files
    try:
        _abandoned = True
        for d in list(_pending):
            _rmtree(d)
        _pending.clear()
        for p in reversed(_made):
            _rmdir(p)
        _made.clear()
    finally:
        _lock.release()


def target_problem(path: str | os.PathLike[str]) -> str | None:
    """Why ``path`` cannot be written as a new or replaced file, or None if it can.

    Checks what can be known before any work: the directory exists, is a directory and
    is writable; ``path`` itself is not a directory or another non-regular file.
    """
    p = written(path)
    parent = p.parent
    if p.is_symlink():  # still a link once resolved: links that lead to each other
        return "is a loop of symbolic links"
    if p.is_dir():
        return "is a directory"
    if p.exists() and not p.is_file():
        return "exists and is not a regular file"
    if not parent.exists():
        return f"directory {parent} does not exist"
    if not parent.is_dir():
        return f"{parent} is not a directory"
    if not _writable(parent):
        return f"directory {parent} is not writable"
    return None


def directory_problem(path: str | os.PathLike[str]) -> str | None:
    """Why the directory ``path`` cannot be created (if missing) and written, or None."""
    p = pathlib.Path(path)
    if p.exists() and not p.is_dir():
        return "exists and is not a directory"
    existing = next((q for q in (p, *p.parents) if q.exists()), None)
    if existing is None:
        return "no part of the path exists"
    if not existing.is_dir():
        return f"{existing} is not a directory"
    if not _writable(existing):
        return f"directory {existing} is not writable"
    return None


def _writable(directory: pathlib.Path) -> bool:
    """Whether this process may create files in ``directory`` (effective ids and capabilities)."""
    effective = os.access in os.supports_effective_ids
    return os.access(directory, os.W_OK | os.X_OK, effective_ids=effective)
