"""CI: the sdist must build the package from nothing but itself, and carry no benchmark data.

Usage: python .ci/check_sdist.py dist/hkmatch-X.Y.Z.tar.gz
Checks that the Rust sources (both crates, the workspace manifest and lock file), the
Python package with its type stub and ``py.typed`` are inside, and that no mesh,
ground-truth or benchmark file (research licence: never redistributed) and nothing
large is.
"""

from __future__ import annotations

import sys
import tarfile
from pathlib import PurePosixPath

REQUIRED = [
    "pyproject.toml",
    "Cargo.toml",
    "Cargo.lock",
    "README.md",
    "rust/hkmatch-core/Cargo.toml",
    "rust/hkmatch-core/src/lib.rs",
    "rust/hkmatch-py/Cargo.toml",
    "rust/hkmatch-py/src/lib.rs",
    "python/hkmatch/__init__.py",
    "python/hkmatch/_core.pyi",
    "python/hkmatch/py.typed",
]
#: mesh formats, correspondence files and benchmark tables of ../shared/data
DATA_SUFFIXES = {".off", ".ply", ".obj", ".stl", ".vts", ".pid", ".info", ".tsv", ".npz", ".npy"}
MAX_BYTES = 1 << 20


def main(path: str) -> int:
    """Check the sdist at `path`; print the problems and return 1, or 0."""
    with tarfile.open(path) as tar:
        members = [m for m in tar.getmembers() if m.isfile()]
    names = {str(PurePosixPath(*PurePosixPath(m.name).parts[1:])): m for m in members}
    problems = [f"missing {r}" for r in REQUIRED if r not in names]
    for name, m in sorted(names.items()):
        p = PurePosixPath(name)
        if p.suffix.lower() in DATA_SUFFIXES or "shared" in p.parts or "data" in p.parts:
            problems.append(f"benchmark data must not ship: {name}")
        if p.suffix in (".so", ".pyd", ".dylib"):
            problems.append(f"a built binary must not ship: {name}")
        if m.size > MAX_BYTES:
            problems.append(f"{name} is {m.size} bytes (over {MAX_BYTES})")
    rs = [n for n in names if n.endswith(".rs")]
    for p in problems:
        print(f"sdist: {p}", file=sys.stderr)
    if problems:
        return 1
    print(f"sdist ok: {len(names)} files, {len(rs)} Rust sources, stub and py.typed, no data")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
