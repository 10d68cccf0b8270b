"""Output folders (``export``, ``report``) written safely.

A folder is written under a temp name beside its target and renamed into place at the end, so
a failure leaves the target as it was. Every folder written here holds a small manifest,
``.thrifty-study-output.json`` (the tool, the kind of folder, the software version and the list
of files it wrote). ``overwrite`` replaces only such a folder, of the same kind, holding nothing
but the files its manifest lists, and never a folder that holds (at any depth) a protected file
such as the study file; anything else is refused with one line and left untouched.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from study.errors import ExportError
from thrifty_core.outpaths import check_parent

MANIFEST = ".thrifty-study-output.json"
TOOL = "thrifty-study"


def _software() -> str:
    from study.store import SOFTWARE

    return SOFTWARE


def _files(root: Path) -> list[str]:
    """Every entry under ``root`` that is not a folder, relative, sorted ('/'-separated)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            out.append(os.path.relpath(os.path.join(dirpath, name), root).replace(os.sep, "/"))
    return sorted(out)


def _same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def read_manifest(folder: Path) -> dict | None:
    try:
        m = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("tool") == TOOL else None


def check_output_folder(
    out_dir: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    kind: str = "export",
    protect: Iterable[str | os.PathLike[str]] = (),
    flag: str = "--out",
) -> Path:
    """Refuse (ExportError, one line) unless ``out_dir`` may be written; return it resolved."""
    given = Path(out_dir)
    out = Path(os.path.abspath(given)).resolve()  # symlinks, '.', '..' (an absent tail kept)
    what = f"{flag} {given}"
    if out == out.parent:
        raise ExportError(f"{what}: cannot write over the root folder")
    protected = [Path(p) for p in protect]
    for p in protected:
        for q in (p, Path(f"{p}-wal"), Path(f"{p}-shm")):
            if _holds_by_path(out, q):
                raise ExportError(
                    f"{what}: holds the study file {p}; choose a folder of its own (e.g. a new one beside it)"
                )
    if os.path.lexists(out):
        if not out.is_dir():
            raise ExportError(f"{what}: exists and is not a folder")
        if any(out.iterdir()):
            if not overwrite:
                raise ExportError(
                    f"{what}: the folder is not empty; choose a new or empty folder, "
                    f"or pass --overwrite to replace an earlier {kind} folder"
                )
            m = read_manifest(out)
            if m is None:
                raise ExportError(
                    f"{what}: not a folder written by thrifty-study (no {MANIFEST}); "
                    "--overwrite replaces only an earlier export or report folder"
                )
            if m.get("kind") != kind:
                raise ExportError(
                    f"{what}: holds a thrifty-study {m.get('kind')!r} folder, not "
                    f"{kind!r}; --overwrite replaces only an earlier {kind}"
                )
            listed = set(m.get("files") or []) | {MANIFEST}
            present = _files(out)
            for f in present:  # a protected file hard-linked in under a listed name
                if any(_same_file(out / f, p) for p in protected):
                    raise ExportError(
                        f"{what}: {f} is the study file (a hard link); refusing to replace the folder"
                    )
            extra = [f for f in present if f not in listed]
            if extra:
                more = f" and {len(extra) - 1} more" if len(extra) > 1 else ""
                raise ExportError(
                    f"{what}: holds {extra[0]}{more}, which thrifty-study did not "
                    "write; refusing to replace the folder"
                )
    check_parent(out, what)
    return out


def _holds_by_path(out: Path, protected: Path) -> bool:
    """Does the folder ``out`` (absolute, resolved) hold ``protected`` at any depth?"""
    try:
        rp = protected.resolve()
    except OSError:
        return False
    return rp == out or out in rp.parents


def _remove_written(folder: Path, manifest: dict) -> None:
    """Remove the files a manifest lists, then the folders left empty (nothing else)."""
    for rel in list(manifest.get("files") or []) + [MANIFEST]:
        p = folder / rel
        if p.is_file() or p.is_symlink():
            p.unlink(missing_ok=True)
    for dirpath, _, _ in sorted(os.walk(folder), key=lambda t: -len(t[0])):
        try:
            os.rmdir(dirpath)
        except OSError:
            pass


@contextmanager
def atomic_folder(
    out_dir: str | Path,
    overwrite: bool = False,
    *,
    kind: str = "export",
    protect: Iterable[str | os.PathLike[str]] = (),
) -> Iterator[Path]:
    """Yield a temp folder; on success it becomes ``out_dir`` (absent or empty, or — with
    ``overwrite`` — an earlier folder of this ``kind`` written here; see the module
    docstring); on failure it is removed and ``out_dir`` is untouched. Missing parent
    folders are created (and removed again on failure)."""
    protect = list(protect)
    out = check_output_folder(out_dir, overwrite=overwrite, kind=kind, protect=protect)
    created: list[Path] = []
    q = out.parent
    while not q.exists():
        created.append(q)
        q = q.parent
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    except OSError as e:
        _rmdirs(created)
        raise ExportError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    try:
        yield tmp
        manifest = {
            "tool": TOOL,
            "kind": kind,
            "software": _software(),
            "written_wall": time.time(),
            "files": _files(tmp),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
        os.chmod(tmp, 0o777 & ~_umask())
        # re-check right before the swap: the folder may have changed meanwhile
        check_output_folder(out, overwrite=overwrite, kind=kind, protect=protect)
        if out.exists():
            old_manifest = read_manifest(out)
            if old_manifest is not None:
                old = out.with_name(f".{out.name}.old-{os.getpid()}-{time.time_ns()}")
                os.rename(out, old)
                os.rename(tmp, out)
                _remove_written(old, old_manifest)
            else:  # empty
                out.rmdir()
                os.rename(tmp, out)
        else:
            os.rename(tmp, out)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        _rmdirs(created)
        raise ExportError(f"{out}: writing failed ({e.strerror or e}); nothing was written") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _rmdirs(created)
        raise


def _rmdirs(folders: list[Path]) -> None:
    for d in folders:  # deepest first
        try:
            d.rmdir()
        except OSError:
            return


def _umask() -> int:
    from thrifty_core.outpaths import file_mode

    return 0o666 & ~file_mode()
