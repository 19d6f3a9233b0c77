"""Atomic file output: write beside the target, then replace it; on failure leave nothing."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import tempfile
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def replacing(path: str | os.PathLike[str], suffix: str | None = None) -> Iterator[pathlib.Path]:
    """A temporary path in ``path``'s directory that replaces ``path`` when the block succeeds.

    The temporary file keeps ``path``'s extension (or ``suffix``), so writers that choose a
    format by extension still work. If the block raises (KeyboardInterrupt included) the
    temporary file is removed and an existing ``path`` is left untouched.
    """
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                               suffix=path.suffix if suffix is None else suffix)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with replacing(path, suffix=".tmp") as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | os.PathLike[str], data: Any, **options: Any) -> None:
    """Write ``data`` as indented JSON (and a final newline) to ``path`` atomically.

    ``options`` go to ``json.dumps`` (e.g. ``sort_keys``, ``allow_nan``).
    """
    write_text(path, json.dumps(data, indent=2, **options) + "\n")
