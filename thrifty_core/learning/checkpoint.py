"""Agent checkpoints: a directory with ``weights.pt`` and ``agent.json``.

- ``weights.pt``: ``torch.save`` of a flat ``{name: tensor}`` dict (nothing else), loaded with
  ``torch.load(..., weights_only=True)``.
- ``agent.json``: format version, the full :class:`AgentConfig`, thresholds and tuner state
  (including this iteration's samples), fitted flags, the agent version, the numpy RNG state,
  library versions, and the SHA-256 of ``weights.pt``.

Both files are written to temporary names and renamed into place, weights first, JSON last:
the JSON is the commit record, and its hash catches a weights file from another save or a
truncated one. No pickled objects. Any problem on load raises :class:`CheckpointError`.
Decisions round-trip bit-for-bit (inference depends only on the saved tensors and thresholds).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from thrifty_core.errors import ThriftyError
from thrifty_core.learning.agent import FORMAT_VERSION, Agent
from thrifty_core.learning.errors import CheckpointError

WEIGHTS_FILE = "weights.pt"
META_FILE = "agent.json"


def _versions() -> dict[str, str]:
    try:
        from importlib.metadata import version

        own = version("thrifty-study")
    except Exception:  # noqa: BLE001 - not installed (running from a source tree)
        own = "unknown"
    return {
        "thrifty-study": own,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write(path: Path, write: Any) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def save_agent(agent: Agent, directory: str | os.PathLike[str]) -> Path:
    """Write ``agent`` to ``directory`` (created if needed); returns the directory path."""
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CheckpointError(f"cannot create checkpoint directory {d}: {exc}") from exc
    tensors = {k: v.detach().cpu().contiguous() for k, v in agent.state_tensors().items()}
    meta = agent.meta()
    try:
        _atomic_write(d / WEIGHTS_FILE, lambda fh: torch.save(tensors, fh))
        meta["weights_sha256"] = _sha256(d / WEIGHTS_FILE)
        meta["versions"] = _versions()
        text = json.dumps(meta, indent=1, sort_keys=True, allow_nan=False)
        _atomic_write(d / META_FILE, lambda fh: fh.write(text.encode("utf-8")))
    except OSError as exc:
        raise CheckpointError(f"cannot write checkpoint to {d}: {exc}") from exc
    return d


def read_checkpoint_meta(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The parsed ``agent.json`` (for listings: algorithm, version, thresholds)."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint directory {d} does not exist")
    p = d / META_FILE
    if not p.is_file():
        raise CheckpointError(f"checkpoint {d} has no {META_FILE} (not a checkpoint, or an unfinished save)")
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"checkpoint {p} is not valid JSON: {exc}") from exc
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint {p} must hold a JSON object")
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {p} has format {meta.get('format')!r}; this code reads format {FORMAT_VERSION}"
        )
    return meta


def load_agent(directory: str | os.PathLike[str]) -> Agent:
    """Load an agent saved by :func:`save_agent`; raises CheckpointError on any problem."""
    d = Path(directory)
    meta = read_checkpoint_meta(d)
    w = d / WEIGHTS_FILE
    if not w.is_file():
        raise CheckpointError(f"checkpoint {d} has no {WEIGHTS_FILE}")
    expected = meta.get("weights_sha256")
    if not isinstance(expected, str) or _sha256(w) != expected:
        raise CheckpointError(f"checkpoint {w} does not match its {META_FILE} (corrupt or from another save)")
    try:
        tensors = torch.load(w, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises many exception types on corrupt files
        raise CheckpointError(f"cannot read {w}: {exc}") from exc
    if not isinstance(tensors, dict) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in tensors.items()
    ):
        raise CheckpointError(f"{w} must hold a dict of named tensors")
    meta = {k: v for k, v in meta.items() if k not in ("weights_sha256", "versions")}
    try:
        return Agent.from_parts(meta, tensors)
    except ThriftyError as exc:  # LearningError, or UnknownNameError for the algorithm
        raise CheckpointError(f"checkpoint {d} is inconsistent: {exc}") from exc
