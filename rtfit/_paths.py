"""Where rtfit's own files are: the shipped scenes, and the repository's ``reference/``.

The scene files (``scenes/*.cfg`` and their guide ``scenes/README.md``) ship inside the
package as ``rtfit.scenes`` (``pyproject.toml`` maps that package to ``scenes/``), so an
installed rtfit finds them with :mod:`importlib.resources`. Run from a source checkout
(the package imported from the repository, as the tests do), they are the checkout's
``scenes/``. The C++ reference program, its images and the recorded benchmarks under
``reference/`` belong to the repository only: :func:`reference_dir` raises
:class:`~rtfit.errors.RtfitError` with one line saying so when rtfit is an installed copy.
"""

from __future__ import annotations

import importlib.resources
import pathlib

from rtfit.errors import RtfitError

__all__ = ["REPOSITORY_ONLY", "checkout", "scenes_dir", "scene_file", "reference_path",
           "reference_dir"]

#: The one line that a command needing ``reference/`` gives in an installed rtfit.
REPOSITORY_ONLY = ("the C++ reference program, its images and the recorded benchmarks are in "
                   "the rtfit repository's reference/, not in an installed rtfit: run this "
                   "from a checkout of the repository")

_PACKAGE = pathlib.Path(__file__).resolve().parent


def checkout() -> pathlib.Path | None:
    """The repository root when rtfit runs from a source checkout, else None."""
    root = _PACKAGE.parent
    if (root / "pyproject.toml").is_file() and (root / "scenes").is_dir():
        return root
    return None


def scenes_dir() -> pathlib.Path:
    """The directory of the shipped ``.cfg`` scenes (``reflect.cfg``, ``refract.cfg`` …)."""
    root = checkout()
    if root is not None:
        return root / "scenes"
    # installed: package data in rtfit/scenes/ (a wheel installs as plain files)
    return pathlib.Path(str(importlib.resources.files("rtfit") / "scenes"))


def scene_file(name: str) -> pathlib.Path:
    """The shipped scene ``name`` (``"refract"`` or ``"refract.cfg"``)."""
    stem = name[:-4] if name.endswith(".cfg") else name
    return scenes_dir() / f"{stem}.cfg"


def reference_path() -> pathlib.Path:
    """Where the repository's ``reference/`` folder is (absent in an installed rtfit)."""
    return (checkout() or _PACKAGE.parent) / "reference"


def reference_dir() -> pathlib.Path:
    """The repository's ``reference/`` folder (C++ program, reference images, benchmarks).

    Raises:
        RtfitError: rtfit is an installed copy, which does not include ``reference/``.
    """
    path = reference_path()
    if not path.is_dir():
        raise RtfitError(REPOSITORY_ONLY)
    return path
