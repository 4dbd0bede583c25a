"""Fuzz every mesh reader and print the outcomes: valid / InputError / other.

Each case is a small valid file (OFF, PLY ascii and binary, OBJ, STL ascii and
binary, written by trimesh) with one to three random mutations (truncation,
byte flips, garbage or non-finite tokens, huge or negative counts, wrong face
arities, empty files, random bytes; see tests/fuzz_cases.py).  ``Shape.load``
must end every case in a valid Shape or an InputError naming the file, within
the time limit; "other" (any other exception, a stray warning, a timeout) must
be zero.  With ``--cli N`` the first N cases also go through ``hkmatch match``
in a subprocess, which must exit 0 or 2, print one stderr line on 2 and leave
no output file.

    python benchmarks/fuzz_readers.py [--cases 20000] [--seed 0] [--cli 200]
"""

from __future__ import annotations

import argparse
import collections
import platform
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
sys.path.insert(0, str(HERE))

import fuzz_cases as fc  # noqa: E402
import hkmatch  # noqa: E402
import trimesh  # noqa: E402
from _machine import cpu_model  # noqa: E402


def run_cli(src: Path, target: Path, out: Path) -> str:
    """Outcome of ``hkmatch match`` on one case: "exit 0", "exit 2" or "other: ..."."""
    proc = subprocess.run(
        [sys.executable, "-m", "hkmatch.cli", "match", str(src), str(target), "-o", str(out)]
        + ["--k", "8", "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode == 0:
        return "exit 0" if out.exists() and not proc.stderr else "other: exit 0 but " + proc.stderr
    if proc.returncode != 2:
        return f"other: exit {proc.returncode}: {proc.stderr[-300:]}"
    lines = proc.stderr.splitlines()
    if len(lines) != 1 or not lines[0].startswith("hkmatch: error: "):
        return f"other: stderr not one error line: {proc.stderr[-300:]!r}"
    if out.exists() or len(list(out.parent.iterdir())) != 1:
        return "other: exit 2 left an output file"
    return "exit 2"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cli", type=int, default=200, help="cases also run through the CLI")
    ap.add_argument("--seconds", type=float, default=10.0, help="time limit per case")
    args = ap.parse_args()

    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    examples: dict[str, tuple] = {}
    cli: collections.Counter = collections.Counter()
    slowest = (0.0, -1)
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="hkmatch-fuzz-") as tmp:
        d = Path(tmp)
        target = d / "target.off"
        target.write_bytes(fc.valid_file("off", 2))
        for i in range(args.cases):
            rng = random.Random(args.seed * 10**9 + i)
            fmt, names, data = fc.make_case(rng)
            path = d / f"case{fc.FORMATS[fmt][0]}"
            path.write_bytes(data)
            t0 = time.perf_counter()
            outcome = fc.check_load(path, args.seconds)
            dt = time.perf_counter() - t0
            slowest = max(slowest, (dt, i))
            key = outcome if not outcome.startswith("other") else "other"
            counts[fmt][key] += 1
            if key == "other":
                examples.setdefault(outcome[:120], (i, fmt, names))
            if i < args.cli:
                case_dir = d / f"cli{i}"
                case_dir.mkdir()
                src = case_dir / path.name
                src.write_bytes(data)
                res = run_cli(src, target, case_dir / "map.txt")
                cli[res if not res.startswith("other") else "other"] += 1
                if res.startswith("other"):
                    examples.setdefault("cli " + res[:120], (i, fmt, names))
    total = sum(counts.values(), collections.Counter())
    print(f"# fuzz_readers: {args.cases} cases, seed {args.seed}, limit {args.seconds} s/case")
    print(f"# {cpu_model()}; python {platform.python_version()}; hkmatch {hkmatch.__version__}")
    print(f"# trimesh {trimesh.__version__}; {time.perf_counter() - t_all:.1f} s in all")
    print(f"# command: python benchmarks/fuzz_readers.py --cases {args.cases} --seed {args.seed}")
    print(f"{'format':<12} {'cases':>7} {'valid':>7} {'InputError':>11} {'other':>6}")
    for fmt in sorted(counts):
        c = counts[fmt]
        n = sum(c.values())
        print(f"{fmt:<12} {n:>7} {c['valid']:>7} {c['input-error']:>11} {c['other']:>6}")
    n = sum(total.values())
    print(f"{'all':<12} {n:>7} {total['valid']:>7} {total['input-error']:>11} {total['other']:>6}")
    print(f"slowest case: {slowest[0]:.2f} s (case {slowest[1]})")
    if args.cli:
        print(
            f"CLI on the first {min(args.cli, args.cases)} cases: exit 0 {cli['exit 0']}, "
            f"exit 2 {cli['exit 2']}, other {cli['other']}"
        )
    for what, ex in examples.items():
        print(f"OTHER {what}  (case {ex[0]}, {ex[1]}, {ex[2]})")
    sys.exit(1 if total["other"] or cli["other"] else 0)


if __name__ == "__main__":
    main()
