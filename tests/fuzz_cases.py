"""Mutated mesh files for fuzzing the readers (shared by tests/test_fuzz.py and
benchmarks/fuzz_readers.py).

Every case starts from a small valid file written with trimesh (OFF, PLY ascii,
PLY binary, OBJ, STL ascii, STL binary) and applies one or more mutations drawn
from a :class:`random.Random`: truncation, byte flips, garbage or non-finite
tokens, huge or negative counts, wrong face arities, empty files, random bytes.
:func:`check_load` runs ``Shape.load`` on a case under a time limit and says
how it ended: ``"valid"``, ``"input-error"`` or ``"other: ..."``.
"""

from __future__ import annotations

import random
import re
import signal
import struct
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import trimesh

#: (suffix, trimesh export file_type, export keyword arguments)
FORMATS: dict[str, tuple[str, str, dict]] = {
    "off": (".off", "off", {}),
    "ply-ascii": (".ply", "ply", {"encoding": "ascii"}),
    "ply-binary": (".ply", "ply", {"encoding": "binary"}),
    "obj": (".obj", "obj", {}),
    "stl-ascii": (".stl", "stl_ascii", {}),
    "stl-binary": (".stl", "stl", {}),
}

GARBAGE = [
    "nan",
    "NaN",
    "inf",
    "-inf",
    "1e999",
    "-1e999",
    "1e300",
    "-1",
    "-99999",
    "0",
    "99999999999999999999",
    "4294967295",
    "2147483648",
    "abc",
    "0x1F",
    "1.2.3",
    "--",
    "\x00",
    "\xff\xfe",
    "é",
    "#",
    "3 3 3 3",
    "",
    "f",
    "v",
    "end_header",
    "facet",
    "element face 5",
]
HUGE = [10**6, 10**9, 2**31 - 1, 2**31, 2**32 - 1, 2**32, 2**63 - 1, 10**30, -1, -(2**31), 0]


def base_meshes() -> list[tuple[np.ndarray, np.ndarray]]:
    """Small valid meshes: a tetrahedron, a quad and a 42-vertex icosphere."""
    tet = (
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64),
        np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64),
    )
    quad = (
        np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=np.float64),
        np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int64),
    )
    ico = trimesh.creation.icosphere(subdivisions=1)
    return [tet, quad, (np.array(ico.vertices), np.array(ico.faces, dtype=np.int64))]


def valid_file(fmt: str, mesh_index: int = 0) -> bytes:
    """The bytes of a valid file of ``fmt`` holding base mesh ``mesh_index``."""
    V, F = base_meshes()[mesh_index]
    _, file_type, kw = FORMATS[fmt]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = trimesh.Trimesh(V, F, process=False).export(file_type=file_type, **kw)
    return data.encode() if isinstance(data, str) else bytes(data)


# -- mutations: (data, rng) -> data -----------------------------------------------------
def _truncate(data: bytes, rng: random.Random) -> bytes:
    return data[: rng.randrange(0, max(len(data), 1))]


def _flip_bytes(data: bytes, rng: random.Random) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        i = rng.randrange(len(b))
        b[i] ^= rng.choice([1 << rng.randrange(8), rng.randrange(1, 256)])
    return bytes(b)


def _set_bytes(data: bytes, rng: random.Random) -> bytes:
    """Overwrite a byte with a printable character likely to confuse a parser."""
    if not data:
        return data
    b = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        b[rng.randrange(len(b))] = ord(rng.choice("0123456789-+.eE naif\n\t#/"))
    return bytes(b)


_TOKEN = re.compile(rb"[^\s]+")


def _tokens(data: bytes) -> list[re.Match]:
    return list(_TOKEN.finditer(data))


def _replace_token(data: bytes, rng: random.Random, choices: list[str]) -> bytes:
    toks = _tokens(data)
    if not toks:
        return data
    t = rng.choice(toks)
    new = rng.choice(choices).encode("utf-8", "surrogateescape")
    return data[: t.start()] + new + data[t.end() :]


def _garbage_token(data: bytes, rng: random.Random) -> bytes:
    return _replace_token(data, rng, GARBAGE)


def _non_finite(data: bytes, rng: random.Random) -> bytes:
    """Replace a number that looks like a coordinate (has a '.' or 'e') by nan/inf."""
    toks = [t for t in _tokens(data) if re.fullmatch(rb"-?\d*\.\d*(e[-+]?\d+)?", t.group())]
    if not toks:
        return _replace_token(data, rng, ["nan", "inf", "-inf"])
    t = rng.choice(toks)
    new = rng.choice([b"nan", b"inf", b"-inf", b"NaN", b"1e999", b"-nan"])
    return data[: t.start()] + new + data[t.end() :]


def _insert_token(data: bytes, rng: random.Random) -> bytes:
    toks = _tokens(data)
    pos = rng.choice(toks).end() if toks else 0
    return data[:pos] + b" " + rng.choice(GARBAGE).encode("utf-8", "surrogateescape") + data[pos:]


def _huge_count(data: bytes, rng: random.Random) -> bytes:
    """Replace a declared count (OFF counts, PLY element, STL binary count, any integer)."""
    n = rng.choice(HUGE)
    m = re.search(rb"(?m)^element (vertex|face) (\d+)", data)
    if m and rng.random() < 0.7:
        el = [mm for mm in re.finditer(rb"(?m)^element (vertex|face) (\d+)", data)]
        m = rng.choice(el)
        return data[: m.start(2)] + str(n).encode() + data[m.end(2) :]
    if data.startswith(b"OFF") and rng.random() < 0.8:
        lines = data.split(b"\n")
        if len(lines) > 1:
            parts = lines[1].split()
            if parts:
                parts[rng.randrange(len(parts))] = str(n).encode()
                lines[1] = b" ".join(parts)
            return b"\n".join(lines)
    if len(data) >= 84 and not data[:5].lower().startswith(b"solid") and rng.random() < 0.8:
        return data[:80] + struct.pack("<I", n % 2**32) + data[84:]
    ints = [t for t in _tokens(data) if re.fullmatch(rb"\d+", t.group())]
    if not ints:
        return data
    t = rng.choice(ints)
    return data[: t.start()] + str(n).encode() + data[t.end() :]


def _face_arity(data: bytes, rng: random.Random) -> bytes:
    """Change how many vertices a face line has (OFF, PLY ascii, OBJ, STL ascii)."""
    lines = data.split(b"\n")
    if data.startswith(b"OFF") or data.startswith(b"ply"):
        # face lines: an integer count followed by integer ids
        idx = [
            i for i, ln in enumerate(lines) if re.fullmatch(rb"\s*\d+(\s+\d+){2,}\s*", ln) and i > 1
        ]
        if idx:
            i = rng.choice(idx)
            parts = lines[i].split()
            how = rng.randrange(4)
            if how == 0:
                parts[0] = str(rng.choice([0, 1, 2, 4, 5, 100, -3])).encode()
            elif how == 1:
                parts = parts[:-1]
            elif how == 2:
                parts = parts + [b"0"]
            else:
                parts = [b"4"] + parts[1:] + [parts[1]]
            lines[i] = b" ".join(parts)
            return b"\n".join(lines)
    idx = [i for i, ln in enumerate(lines) if ln.startswith(b"f ")]
    if idx:
        i = rng.choice(idx)
        parts = lines[i].split()
        how = rng.randrange(3)
        if how == 0:
            parts = parts[:-1]
        elif how == 1:
            parts = parts[:2]
        else:
            parts = parts + [parts[1] if len(parts) > 1 else b"1"]
        lines[i] = b" ".join(parts)
        return b"\n".join(lines)
    idx = [i for i, ln in enumerate(lines) if ln.strip().startswith(b"vertex")]
    if idx:  # STL ascii: drop or repeat a vertex line of a facet
        i = rng.choice(idx)
        if rng.random() < 0.5:
            del lines[i]
        else:
            lines.insert(i, lines[i])
        return b"\n".join(lines)
    return _flip_bytes(data, rng)


def _drop_or_repeat_lines(data: bytes, rng: random.Random) -> bytes:
    lines = data.split(b"\n")
    if len(lines) < 2:
        return data
    i = rng.randrange(len(lines))
    if rng.random() < 0.5:
        del lines[i]
    else:
        lines.insert(i, lines[i])
    return b"\n".join(lines)


def _empty(data: bytes, rng: random.Random) -> bytes:
    return rng.choice([b"", b"\n", b" ", b"\x00", data[:3], data[:10]])


def _random_bytes(data: bytes, rng: random.Random) -> bytes:
    n = rng.choice([1, 16, 100, len(data), 4096])
    return bytes(rng.randrange(256) for _ in range(n))


def _header_only(data: bytes, rng: random.Random) -> bytes:
    m = re.search(rb"end_header\r?\n", data)
    if m:
        return data[: m.end()]
    return data[: data.find(b"\n") + 1] if b"\n" in data else data


MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "truncate": _truncate,
    "flip-bytes": _flip_bytes,
    "set-bytes": _set_bytes,
    "garbage-token": _garbage_token,
    "non-finite": _non_finite,
    "insert-token": _insert_token,
    "huge-count": _huge_count,
    "face-arity": _face_arity,
    "lines": _drop_or_repeat_lines,
    "empty": _empty,
    "random-bytes": _random_bytes,
    "header-only": _header_only,
}


def make_case(rng: random.Random) -> tuple[str, list[str], bytes]:
    """A random case: ``(format, mutation names, file bytes)``."""
    fmt = rng.choice(sorted(FORMATS))
    data = valid_file(fmt, rng.randrange(len(base_meshes())))
    names = [rng.choice(sorted(MUTATIONS)) for _ in range(rng.choice([1, 1, 1, 2, 3]))]
    for name in names:
        data = MUTATIONS[name](data, rng)
    return fmt, names, data


# -- running a case ---------------------------------------------------------------------
class CaseTimeout(Exception):
    """A case ran longer than its time limit."""


@contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Raise :class:`CaseTimeout` in the main thread after ``seconds`` (SIGALRM)."""

    def _raise(signum, frame):
        raise CaseTimeout(f"took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def check_load(path: Path, seconds: float = 10.0) -> str:
    """Load ``path``; ``"valid"``, ``"input-error"`` or ``"other: <what went wrong>"``.

    A valid result must be a Shape with finite float64 ``V`` and in-range int64
    ``F``; an InputError must name the file.
    """
    import hkmatch

    try:
        with time_limit(seconds), warnings.catch_warnings():
            warnings.simplefilter("error")  # a stray RuntimeWarning is a bug too
            warnings.simplefilter("ignore", hkmatch.ShapeWarning)
            s = hkmatch.Shape.load(path)
    except hkmatch.InputError as exc:
        if str(path) not in str(exc):
            return f"other: InputError without the file name: {exc}"
        if "\n" in str(exc):
            return f"other: InputError message of several lines: {exc!r}"
        return "input-error"
    except CaseTimeout as exc:
        return f"other: timeout ({exc})"
    except BaseException as exc:  # noqa: BLE001 - the point is to catch everything
        if isinstance(exc, KeyboardInterrupt):
            raise
        return f"other: {type(exc).__name__}: {exc}"
    ok = (
        s.V.dtype == np.float64
        and s.F.dtype == np.int64
        and s.V.ndim == 2
        and s.V.shape[1] == 3
        and s.F.ndim == 2
        and s.F.shape[1] == 3
        and bool(np.all(np.isfinite(s.V)))
        and int(s.F.min()) >= 0
        and int(s.F.max()) < s.n_vertices
        and np.isfinite(s.area)
        and s.area > 0
    )
    return "valid" if ok else "other: invalid Shape"
