"""The results store shared by ``hkmatch batch`` and ``hkmatch bench``.

One folder ``OUT``:

``results.jsonl``
    One JSON object per finished pair (or failed pair, ``"status": "error"``), appended
    with a single ``write`` and fsynced by the one process that drives the run; a
    re-run first drops a trailing partial line left by a killed run.  The latest line
    of a pair is its result.
``maps/<source>__<target>.npy``
    The vertex map, written by the worker to a temporary name, fsynced and renamed, so
    it is always whole; it is renamed into place before the pair's line is written.
``options.json``
    The run's identity (the match options and whatever else changes results); a
    re-run with another identity is refused rather than mixed.
``.lock``
    Held (``flock``) by the running driver: two runs into one folder are refused.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ._atomic import write_atomic
from .shape import InputError

__all__ = [
    "ResultWriter",
    "check_options",
    "jsonable",
    "lock",
    "num",
    "pair_stem",
    "read_results",
    "write_array",
    "write_options",
]


def num(x: Any) -> float | None:
    """``float(x)`` when finite, else None (JSON has no NaN)."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def jsonable(x: Any) -> Any:
    """Plain JSON types for an options dict or a report (large arrays summarised)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist()) if x.size <= 64 else f"<array {x.shape}>"
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return num(x)
    if x is None or isinstance(x, str):
        return x
    return str(x)


def pair_stem(source: str, target: str) -> str:
    """File stem of a pair's outputs: ``<source>__<target>``."""
    return f"{source}__{target}".replace(os.sep, "_")


# -- results.jsonl ----------------------------------------------------------------------
def read_results(path: Path) -> list[dict[str, Any]]:
    """Read results.jsonl, rewriting it without a trailing partial line if there is one."""
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    rows: list[dict[str, Any]] = []
    good = 0  # bytes of complete, valid lines
    for i, line in enumerate(lines):
        last = i == len(lines) - 1
        if not line.strip():
            if not last:
                good += len(line) + 1
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not an object")
        except ValueError:
            if last or all(not x.strip() for x in lines[i + 1 :]):
                break  # a line cut short by an interrupted run
            raise InputError(
                f"{path}:{i + 1}: not a JSON object; remove the line or the file"
            ) from None
        if last:  # valid JSON but no newline: complete it
            rows.append(row)
            good += len(line)
            break
        rows.append(row)
        good += len(line) + 1
    if good != len(data) or (data and not data.endswith(b"\n")):
        keep = data[:good]
        if keep and not keep.endswith(b"\n"):
            keep += b"\n"

        def write(fh: Any) -> None:
            fh.write(keep)
            fh.flush()
            os.fsync(fh.fileno())

        write_atomic(path, write)
    return rows


class ResultWriter:
    """Append one whole JSON line per call, fsynced (one writer per results file)."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def write(self, row: dict[str, Any]) -> None:
        """Append ``row`` as one line with a single ``write`` call, then fsync."""
        line = (json.dumps(row, allow_nan=False, separators=(",", ":")) + "\n").encode()
        n = os.write(self.fd, line)  # a single write call
        while n < len(line):  # pragma: no cover - only on a full disk / signal
            n += os.write(self.fd, line[n:])
        os.fsync(self.fd)

    def close(self) -> None:
        """Close the file."""
        os.close(self.fd)


def write_array(path: Path, arr: np.ndarray | dict[str, np.ndarray]) -> None:
    """Write ``arr`` as ``.npy`` (or ``.npz`` of its fields for a dict), whole or not at all."""

    def write(fh: Any) -> None:
        if isinstance(arr, dict):
            np.savez_compressed(fh, **arr)  # type: ignore[arg-type]
        else:
            np.save(fh, arr)
        fh.flush()
        os.fsync(fh.fileno())

    write_atomic(path, write)


def clean_temporaries(directory: Path) -> None:
    """Remove the temporary files a killed writer left in ``directory``."""
    if directory.is_dir():
        for f in directory.glob(".*.tmp"):
            try:
                f.unlink()
            except OSError:  # pragma: no cover - raced with another cleaner
                pass


# -- the run's identity -----------------------------------------------------------------
def format_options(rec: dict[str, Any], labels: dict[str, str] | None = None) -> str:
    """``k=30, samples=64``: the match options, then the record's other fields."""
    items = [f"{k}={json.dumps(v)}" for k, v in sorted(rec.get("match_options", {}).items())]
    for key, label in (labels or {}).items():
        if key in rec:
            items.append(f"{label}={rec[key]}")
    return ", ".join(items) if items else "defaults"


def check_options(
    out: Path,
    rows: list[dict[str, Any]],
    rec: dict[str, Any],
    *,
    labels: dict[str, str] | None = None,
    legacy: Callable[[list[dict[str, Any]], dict[str, Any]], str | None] | None = None,
) -> None:
    """Refuse to add results made with other options to a folder's earlier ones.

    ``rec`` is this run's identity; ``options.json`` the folder's.  Without
    ``options.json`` (an older folder) ``legacy(rows, rec)`` may name a difference.
    """
    path = out / "options.json"
    if not rows:
        return
    if not path.exists():
        was = legacy(rows, rec) if legacy is not None else None
        if was:
            raise InputError(
                f"{out}: holds results made with other options ({was}; now "
                f"{format_options(rec, labels)}): use another OUT_DIR or delete "
                f"{out / 'results.jsonl'}"
            )
        return
    try:
        old = json.loads(path.read_text())
    except ValueError:
        raise InputError(f"{path}: is not valid JSON; remove it or use another OUT_DIR") from None
    if not isinstance(old, dict) or "match_options" not in old:
        raise InputError(f"{path}: not an hkmatch options record; use another OUT_DIR")
    if json.dumps(old, sort_keys=True) != json.dumps(rec, sort_keys=True):
        raise InputError(
            f"{out}: holds results made with other options ({format_options(old, labels)}; "
            f"now {format_options(rec, labels)}): use another OUT_DIR or delete "
            f"{out / 'results.jsonl'}"
        )


def write_options(out: Path, rec: dict[str, Any]) -> None:
    """Write ``options.json`` atomically."""
    text = (json.dumps(rec, indent=2, sort_keys=True) + "\n").encode()
    write_atomic(out / "options.json", lambda fh: fh.write(text))


def lock(out: Path) -> int:
    """Hold ``OUT/.lock`` for this process; InputError when another run holds it."""
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise InputError(
            f"{out}: another hkmatch run is writing to this folder; wait for it or use "
            "another OUT_DIR"
        ) from None
    return fd


def unlock(fd: int) -> None:
    """Release a :func:`lock`."""
    os.close(fd)
