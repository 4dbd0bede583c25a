"""The ``hkmatch`` command line: match, show, symmetry, demo, batch, bench."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import write_atomic
from .shape import InputError

__all__ = ["main"]


def _landmark(text: str) -> tuple[int, int]:
    try:
        p, q = text.split(":")
        return int(p), int(q)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--landmark must look like P:Q (two vertex ids), got {text!r}"
        ) from None


def _versions() -> dict[str, str]:
    import scipy
    import trimesh

    from . import __version__

    return {
        "hkmatch": __version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "trimesh": trimesh.__version__,
        "python": platform.python_version(),
    }


def write_map(path: str | os.PathLike[str], mapping: np.ndarray) -> None:
    """Write a vertex map: ``.npy`` by suffix, else one id per line; atomically."""
    p = Path(path)
    arr = np.asarray(mapping, dtype=np.int64)
    if p.suffix.lower() == ".npy":
        write_atomic(p, lambda fh: np.save(fh, arr))
    else:
        write_atomic(p, lambda fh: fh.write(("\n".join(map(str, arr.tolist())) + "\n").encode()))


def read_map(path: str | os.PathLike[str], n_source: int, n_target: int) -> np.ndarray:
    """Read a vertex map written by ``hkmatch match`` (``.npy``, else one id per line).

    Raises
    ------
    InputError
        The file is missing or unreadable, an entry is not an integer, the length is not
        ``n_source`` or an id is outside ``-1 .. n_target - 1`` (naming the file).
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file")
    if p.is_dir():
        raise InputError(f"{p}: is a directory, not a map file")
    if p.suffix.lower() == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{p}: cannot be read as a .npy array ({exc})") from None
        if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
            raise InputError(
                f"{p}: must hold a 1-d integer array, got shape {arr.shape} dtype {arr.dtype}"
            )
        ids = arr.astype(np.int64)
    else:
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise InputError(f"{p}: cannot be read as text ({exc})") from None
        vals = []
        for lineno, line in enumerate(text.splitlines(), 1):
            tok = line.split()
            if not tok:
                continue
            if len(tok) != 1:
                raise InputError(f"{p}:{lineno}: expected one vertex id per line, got {line!r}")
            try:
                vals.append(int(tok[0]))
            except ValueError:
                raise InputError(f"{p}:{lineno}: not an integer vertex id: {tok[0]!r}") from None
        ids = np.asarray(vals, dtype=np.int64)
    if ids.shape[0] != n_source:
        raise InputError(
            f"{p}: has {ids.shape[0]} ids but the source has {n_source} vertices (one id per "
            "source vertex)"
        )
    bad = np.flatnonzero((ids < -1) | (ids >= n_target))
    if bad.size:
        raise InputError(
            f"{p}: id {int(ids[bad[0]])} for source vertex {int(bad[0])} is outside -1 .. "
            f"{n_target - 1} (the target has {n_target} vertices)"
        )
    return ids


def _views_arg(text: str) -> list[str]:
    from .plot import VIEWS

    views = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in views if v not in VIEWS]
    if not views or bad:
        raise argparse.ArgumentTypeError(
            f"--views must be a comma-separated list of {', '.join(VIEWS)}, got {text!r}"
        )
    return views


def _size_arg(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--size must look like WIDTHxHEIGHT in pixels, e.g. 960x500, got {text!r}"
        ) from None
    return w, h


def _check_png(path: Path | None, args: argparse.Namespace, errors: bool = False) -> None:
    """Fail before any work on a picture that could not be drawn or written."""
    if path is None:
        return
    from .plot import check_picture

    views = getattr(args, "views", ("front", "back"))
    check_picture(
        path,
        views=views,
        size=getattr(args, "size", None),
        errors=errors,
        up=getattr(args, "up", None),
    )


def _draw(what: str, fn: Any, *args: Any, **kwargs: Any) -> bool:
    """Draw a picture; without matplotlib say so in one line and carry on."""
    try:
        fn(*args, **kwargs)
    except ImportError as exc:
        print(f"hkmatch: warning: {what} not drawn: {exc}", file=sys.stderr)
        return False
    return True


def _report(m: Any, args: argparse.Namespace, extra: dict[str, Any]) -> dict[str, Any]:
    return {
        **extra,
        "landmarks": m.landmarks.tolist(),
        "origin": m.origin,
        "energy": None if not np.isfinite(m.energy) else m.energy,
        "runner_up_ratio": None if not np.isfinite(m.runner_up_ratio) else m.runner_up_ratio,
        "orientation": None if not np.isfinite(m.orientation) else m.orientation,
        "agreement": None if not np.isfinite(m.agreement) else m.agreement,
        "judged": bool(m.judged),
        "timings": m.timings,
        "params": m.params,
        "times": m.times.tolist(),
        "versions": _versions(),
    }


def _write_outputs(m: Any, args: argparse.Namespace, inputs: dict[str, Any]) -> int:
    """Write the optional JSON report, then the map (both atomically)."""
    if args.json:
        rep = _report(m, args, inputs)
        write_atomic(Path(args.json), lambda fh: fh.write(json.dumps(rep, indent=2).encode()))
    write_map(args.output, m.map)
    if not args.quiet:
        print(f"{m!r}\nwrote {args.output}", file=sys.stderr)
    return 0


def _cmd_match(args: argparse.Namespace) -> int:
    from .matching import match
    from .shape import Shape

    _check_png(args.png, args)
    src = Shape.load(args.source)
    tgt = Shape.load(args.target)
    m = match(
        src,
        tgt,
        k=args.k,
        n_times=args.times,
        landmarks=args.landmark or None,
        refine_k=args.refine_k,
        threads=args.threads,
        progress=not args.quiet,
    )
    code = _write_outputs(m, args, {"source": str(args.source), "target": str(args.target)})
    if args.png is not None:
        from . import plot

        if (
            _draw(
                "--png",
                plot.correspondence,
                src,
                tgt,
                m.map,
                args.png,
                views=args.views,
                size=args.size,
                up=args.up,
            )
            and not args.quiet
        ):
            print(f"wrote {args.png}", file=sys.stderr)
    return code


def _cmd_show(args: argparse.Namespace) -> int:
    from . import plot
    from .shape import Shape

    _check_png(args.output, args)
    src = Shape.load(args.source)
    tgt = Shape.load(args.target)
    mapping = read_map(args.map, src.n_vertices, tgt.n_vertices)
    plot.correspondence(
        src, tgt, mapping, args.output, views=args.views, size=args.size, up=args.up
    )
    if not args.quiet:
        print(f"wrote {args.output}", file=sys.stderr)
    return 0


def _cmd_symmetry(args: argparse.Namespace) -> int:
    from .matching import symmetry
    from .shape import Shape

    sh = Shape.load(args.shape)
    m = symmetry(sh, k=args.k, n_times=args.times, threads=args.threads, progress=not args.quiet)
    return _write_outputs(m, args, {"shape": str(args.shape)})


def _cmd_demo(args: argparse.Namespace) -> int:
    from .datasets import articulated_pair
    from .evaluate import geodesic_error
    from .matching import match
    from .shape import Shape

    _check_png(args.png, args, errors=True)
    t0 = time.perf_counter()
    pair = articulated_pair(args.n_vertices, seed=args.seed)
    src = Shape(*pair.source, name="source")
    tgt = Shape(*pair.target, name="target")
    gen = time.perf_counter() - t0
    m = match(src, tgt, k=args.k, n_times=args.times, threads=args.threads, progress=not args.quiet)
    t1 = time.perf_counter()
    err = geodesic_error(tgt, m.map, pair.truth)
    ev = time.perf_counter() - t1
    print(
        f"hkmatch demo: articulated figure, {src.n_vertices} source / {tgt.n_vertices} target "
        f"vertices (target permuted, rotated, scaled), seed {args.seed}"
    )
    print(f"  landmarks            {m.landmarks.tolist()}   (from {m.origin})")
    agree = f"{m.agreement:.2f}" if np.isfinite(m.agreement) else "n/a"
    agree += " (judged)" if m.judged else ""
    print(
        f"  runner-up ratio      {m.runner_up_ratio:.3f}   orientation {m.orientation:+.2f}   "
        f"two-way agreement {agree}"
    )
    print(f"  exact vertex         {np.mean(m.map == pair.truth):7.1%}")
    print(f"  geodesic error<=0.01 {np.mean(err <= 0.01):7.1%}")
    print(f"  geodesic error<=0.05 {np.mean(err <= 0.05):7.1%}")
    print(f"  mean geodesic error  {float(np.mean(err)):.4f}   (units of sqrt(area))")
    print(
        "  timings (s):  "
        + "  ".join(
            [f"generate {gen:.2f}"]
            + [f"{k} {v:.2f}" for k, v in m.timings.items()]
            + [f"evaluate {ev:.2f}"]
        )
    )
    if args.png is not None:
        from . import plot

        # the demo's target is rotated: draw it in the source's frame, fitted to the truth
        R = plot._fit_rotation(tgt.V[pair.truth], src.V)
        if _draw(
            "--png",
            plot.correspondence,
            src,
            tgt,
            m.map,
            args.png,
            errors=(pair.truth, err),
            target_rotation=R,
            title=f"hkmatch demo: {src.n_vertices} vertices, mean error {float(np.mean(err)):.4f}",
        ):
            print(f"  picture              {args.png}")
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--k", type=int, default=100, help="eigenpairs per shape (default 100)")
    p.add_argument("--times", type=int, default=16, help="number of time samples T (default 16)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="threads of the Rust core and of BLAS/LAPACK together (default: all cores)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _picture_options(p: argparse.ArgumentParser, flag: str, help: str) -> None:
    p.add_argument(flag, type=Path, metavar="PIC.png", help=help)
    _view_options(p)


def _view_options(p: argparse.ArgumentParser) -> None:
    """``--views``, ``--size`` and ``--up`` of every command that draws."""
    p.add_argument(
        "--views",
        type=_views_arg,
        default=["front", "back"],
        metavar="V1,V2",
        help="views, e.g. front,back (default), left, right, top, bottom",
    )
    p.add_argument(
        "--size",
        type=_size_arg,
        default=None,
        metavar="WxH",
        help="picture size in pixels (default 960 x 500 per view)",
    )
    p.add_argument(
        "--up",
        choices=["x", "y", "z", "-x", "-y", "-z"],
        default=None,
        help="coordinate axis drawn upright (default: the longest principal axis)",
    )


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> Any:  # usage errors exit 2 with one line
        self.exit(2, f"hkmatch: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``hkmatch`` command."""
    from . import __version__

    ap = _Parser(prog="hkmatch", description="Heat-kernel correspondences between meshes.")
    ap.add_argument("--version", action="version", version=f"hkmatch {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("match", help="dense map from SOURCE to TARGET")
    p.add_argument("source", type=Path)
    p.add_argument("target", type=Path)
    p.add_argument("-o", "--output", required=True, type=Path, help="map file (.npy or text)")
    p.add_argument(
        "--landmark",
        action="append",
        type=_landmark,
        metavar="P:Q",
        help="a known correspondence (repeatable); skips the search",
    )
    p.add_argument(
        "--refine-k",
        type=int,
        default=None,
        metavar="K",
        help="eigenpairs the final refinement goes up to (default: --k); more is more "
        "accurate and costs one eigensolve of K pairs per shape",
    )
    p.add_argument("--json", type=Path, help="write a JSON report here")
    _picture_options(p, "--png", "also draw the correspondence into this PNG")
    _common(p)
    p.set_defaults(func=_cmd_match)

    p = sub.add_parser(
        "show",
        help="draw a map (from `hkmatch match` or anywhere) as a PNG",
        description="Draw SOURCE coloured by position and TARGET coloured through MAP "
        "(one 0-based target vertex id per source vertex, .txt or .npy); unmatched "
        "vertices are grey.",
    )
    p.add_argument("source", type=Path)
    p.add_argument("target", type=Path)
    p.add_argument("map", type=Path, metavar="MAP")
    p.add_argument("-o", "--output", required=True, type=Path, help="the PNG to write")
    _view_options(p)
    p.add_argument("--quiet", action="store_true", help="no messages")
    p.set_defaults(func=_cmd_show)

    p = sub.add_parser("symmetry", help="intrinsic self-symmetry map of SHAPE")
    p.add_argument("shape", type=Path)
    p.add_argument("-o", "--output", required=True, type=Path)
    p.add_argument("--json", type=Path, help="write a JSON report here")
    _common(p)
    p.set_defaults(func=_cmd_symmetry)

    p = sub.add_parser("demo", help="match the built-in articulated figure and score it")
    p.add_argument("--n-vertices", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--png",
        nargs="?",
        const=Path("hkmatch-demo.png"),
        type=Path,
        metavar="PIC",
        help="draw the match and its error (default hkmatch-demo.png)",
    )
    _common(p)
    p.set_defaults(func=_cmd_demo)

    from . import batch, bench

    batch.add_parser(sub)
    bench.add_parser(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        with warnings.catch_warnings():
            if getattr(args, "quiet", False):
                warnings.simplefilter("ignore")
            return int(args.func(args) or 0)
    except InputError as exc:
        print(f"hkmatch: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"hkmatch: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hkmatch: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
