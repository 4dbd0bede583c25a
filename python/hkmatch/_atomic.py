"""Atomic file writes shared by the CLI and the pictures."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from .shape import InputError

__all__ = ["write_atomic"]


def write_atomic(path: Path, writer: Any) -> None:
    """Write through a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(f"{path}: the folder {directory} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            writer(fh)
        os.chmod(tmp, 0o644)  # mkstemp makes the file private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
