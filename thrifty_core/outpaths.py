"""Checks for output paths (and the input files a command reads), made before any slow or
side-effecting work.

One rule for every output path of the tool (files and folders alike): **missing parent folders
are created** — but only when the command goes ahead, and removed again if it fails. The
checks here touch nothing that stays: a writability probe creates and removes one temp file in
the nearest folder that exists.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from thrifty_core.errors import ThriftyError


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (as a name: symlinks are not followed)."""
    p = Path(os.path.abspath(path))
    while not os.path.lexists(p) and p != p.parent:
        p = p.parent
    return p


def probe_writable(folder: Path, what: str) -> None:
    """Refuse unless a file can be created in the existing folder ``folder``."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".thrifty-probe-", dir=folder)
    except OSError as e:
        raise ThriftyError(f"{what}: cannot write in {folder} ({_why(e)})") from None
    os.close(fd)
    os.unlink(tmp)


def check_input_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` is an existing regular file (or a link to one), else one line naming ``what``
    (e.g. ``"--src runs/x.hdf5"``): no such file, or a folder where a file was expected."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        raise ThriftyError(f"{what}: a folder, not a file")
    if os.path.lexists(p) and not p.exists():
        raise ThriftyError(f"{what}: a broken link")
    if p.exists():
        raise ThriftyError(f"{what}: not a regular file")
    raise ThriftyError(f"{what}: no such file")


def check_parent(path: Path, what: str) -> None:
    """The folder that will hold ``path`` exists and is writable, or can be created."""
    anc = nearest_existing(Path(path).parent)
    if not anc.is_dir():
        raise ThriftyError(f"{what}: {anc} is not a folder")
    probe_writable(anc, what)


def check_output_file(
    path: str | os.PathLike[str],
    *,
    flag: str,
    overwrite: bool = False,
    suffixes: Iterable[str] = (),
    inputs: Iterable[str | os.PathLike[str]] = (),
) -> Path:
    """An output file that may be written: absent (or ``overwrite``), not a folder, not one of
    ``inputs``, with one of ``suffixes`` (when given), in a writable (or creatable) folder."""
    p = Path(path)
    what = f"{flag} {p}"
    suffixes = tuple(suffixes)
    if not p.name or p.name in (".", "..") or str(path).endswith(os.sep):
        raise ThriftyError(f"{what}: give a file name, not a folder")
    if os.path.lexists(p) and p.is_dir():
        raise ThriftyError(f"{what}: is a folder; give a file name")
    if suffixes and p.suffix not in suffixes:
        raise ThriftyError(f"{what}: the file name must end in {' or '.join(suffixes)}")
    if os.path.lexists(p):
        if not p.is_file():
            raise ThriftyError(f"{what}: exists and is not a regular file")
        for src in inputs:
            if Path(src).exists() and os.path.samefile(src, p):
                raise ThriftyError(f"{what}: is the input file; choose another output")
        if not overwrite:
            raise ThriftyError(f"{what}: exists; pass --overwrite to replace it")
    check_parent(p, what)
    return p


def check_output_dir(path: str | os.PathLike[str], *, flag: str) -> Path:
    """A folder the command writes into (created if missing): not a file, writable."""
    p = Path(path)
    what = f"{flag} {p}"
    if os.path.lexists(p):
        if not p.is_dir():
            raise ThriftyError(f"{what}: exists and is not a folder")
        probe_writable(p, what)
    else:
        check_parent(p, what)
    return p


@contextlib.contextmanager
def created_parents(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Create the missing parent folders of ``path``; remove those that are still empty if the
    block fails (a refused or failed command leaves no new folder behind)."""
    p = Path(os.path.abspath(path))
    missing: list[Path] = []
    q = p.parent
    while not os.path.lexists(q) and q != q.parent:
        missing.append(q)
        q = q.parent
    try:
        for d in reversed(missing):
            d.mkdir()
    except OSError as e:
        _remove_empty(missing)
        raise ThriftyError(f"{path}: cannot create the folder {d} ({_why(e)})") from None
    try:
        yield Path(path)
    except BaseException:
        _remove_empty(missing)
        raise


def _remove_empty(folders: list[Path]) -> None:
    for d in folders:  # deepest first
        try:
            d.rmdir()
        except OSError:
            return


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` gives a new file (0o666 less the umask)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # not thread-safe; only where /proc is missing
    os.umask(mask)
    return 0o666 & ~mask


def check_number(
    value: float,
    flag: str,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    strict_min: bool = False,
) -> float:
    """A finite number within bounds, or a one-line error naming the flag."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ThriftyError(f"{flag} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ThriftyError(f"{flag} must be a finite number, got {value}")
    if minimum is not None and (v <= minimum if strict_min else v < minimum):
        raise ThriftyError(f"{flag} must be {'>' if strict_min else '>='} {minimum:g}, got {value}")
    if maximum is not None and v > maximum:
        raise ThriftyError(f"{flag} must be <= {maximum:g}, got {value}")
    return v
