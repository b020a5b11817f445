"""Option types, shared flags, output folders and messages of the command line."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Callable

from ..errors import McubedError

PROG = "mcubed"

class UsageError(McubedError):
    """A command line that argparse rejects (unknown option, bad value, ...)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one-line `UsageError` exceptions."""

    def error(self, message: str):  # type: ignore[override]
        sub = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        hint = f"see '{PROG} {sub} --help'" if sub else f"see '{PROG} --help'"
        raise UsageError(f"{message} ({hint})")


# --------------------------------------------------------------------------- option types


def _number(kind: Callable, text: str, name: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{name} must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
    return value


def _fraction(text: str) -> float:
    v = _number(float, text, "value")
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1 (exclusive), got {text}")
    return v


def _positive(text: str) -> float:
    v = _number(float, text, "value")
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _non_negative(text: str) -> float:
    v = _number(float, text, "value")
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text}")
    return v


def _int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        v = _number(int, text, "value")
        if v < low or (high is not None and v > high):
            span = f"at least {low}" if high is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"must be an integer {span}, got {text}")
        return v

    parse.__name__ = "integer"
    return parse


def subject_list(text: str, allow_empty: bool = False) -> list[str]:
    """Argument type: comma-separated built-in subject names (the CLI's and the
    benchmarks'; ``allow_empty`` for those that can run other data instead)."""
    from ..synth.subjects import SUBJECTS

    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names and not allow_empty:
        raise argparse.ArgumentTypeError("give at least one subject")
    unknown = [s for s in names if s not in SUBJECTS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown subject {unknown[0]!r} (choose from {', '.join(SUBJECTS)})")
    return list(dict.fromkeys(names))  # drop repeats, keep order


# --------------------------------------------------------------------------- parser

def _add_voxel_flags(p: argparse.ArgumentParser) -> None:
    from ..inputs import DEFAULT_RESOLUTION

    g = p.add_argument_group("meshes, point clouds and camera studios")
    g.add_argument("--voxel-size", type=_positive, metavar="S",
                   help="voxel edge in the input's world units (default: the longest extent "
                        "over all frames / --resolution)")
    g.add_argument("--resolution", type=_int_at_least(8, 2048), metavar="N", default=DEFAULT_RESOLUTION,
                   help=f"voxels along the longest extent when no voxel size is given (default {DEFAULT_RESOLUTION})")
    g.add_argument("--fps", type=_positive, metavar="F",
                   help="frame rate for meshes, point clouds and NRRD/NIfTI/binvox files that record "
                        "none (default 15; a volume .npz or grid.json keeps its own)")
    g.add_argument("--up", type=int, choices=(0, 1, 2),
                   help="world up axis for the same inputs (default 2)")


def _voxel_options(args: argparse.Namespace):
    from ..inputs import VoxelOptions

    return VoxelOptions(voxel_size=args.voxel_size, resolution=args.resolution, fps=args.fps, up=args.up)


def _add_output_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output")
    g.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bars and no printed summary (with --json: only the JSON)")
    g.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")


def parameters_from_args(args: argparse.Namespace):
    """`Parameters` from the defaults and the options given."""
    from ..pipeline import Parameters

    p = Parameters()
    fit = {k: v for k, v in {
        "split_fraction": args.split_fraction,
        "merge_fraction": args.merge_fraction,
        "min_error_voxels": args.min_error_voxels,
        "max_levels": args.max_levels,
        "min_points": args.min_points,
    }.items() if v is not None}
    if args.surface_fit:
        fit["solid"] = False
    match = {k: v for k, v in {"method": args.matching, "iterations": args.match_iterations,
                               "distance": args.match_distance}.items()
             if v is not None}
    if args.match_predict:
        match["predict"] = True
    ident = {k: v for k, v in {"grouping": args.grouping, "curve": args.curve,
                               "noise_factor": args.noise_factor, "t_sp": args.t_sp}.items()
             if v is not None}
    top = {}
    if args.joints is not None:
        top["joints"] = args.joints
    if args.no_iterative:
        top["iterative"] = False
    if args.max_depth is not None:
        top["max_depth"] = args.max_depth
    if getattr(args, "workers", None) is not None:
        top["workers"] = args.workers
    if args.no_refine:
        top["refine"] = replace(p.refine, enabled=False)
    if getattr(args, "no_hidden_parts", False):
        top["refine"] = replace(top.get("refine", p.refine), hidden=False)
    if args.no_tracking:
        top["tracking"] = replace(p.tracking, enabled=False)
    if args.no_articulation:
        top["articulation"] = replace(p.articulation, enabled=False)
    if getattr(args, "no_steady_spins", False):
        top["spins"] = replace(p.spins, enabled=False)
    if args.no_smoothing:
        top["smoothing"] = False
    # noise (robustness branch)
    if getattr(args, "speck_fraction", None) is not None:
        top["speck_fraction"] = args.speck_fraction
    p = replace(p, fit=replace(p.fit, **fit), match=replace(p.match, **match),
                identify=replace(p.identify, **ident), **top)
    p.validate()
    return p


# --------------------------------------------------------------------------- output folders


def check_output_folder(path: Path, allowed: frozenset[str], what: str) -> None:
    """Refuse, before any work, an output location that cannot or must not be replaced.

    The output folder is replaced as a whole when the new one is complete, so it
    must not be a file, must not hold anything but an earlier output (``allowed``
    names; hidden leftovers of interrupted writes are ignored), and its nearest
    existing ancestor must be writable.
    """
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise McubedError(f"{path}: exists and is not a folder")
        others = sorted(p.name for p in path.iterdir()
                        if p.name not in allowed and not p.name.startswith("."))
        if others:
            raise McubedError(
                f"{path}: folder holds files that are not {what} ({', '.join(others[:3])}"
                f"{', ...' if len(others) > 3 else ''}); choose an empty or new folder")
        if not os.access(path.parent if str(path.parent) else ".", os.W_OK):
            raise McubedError(f"{path.parent}: folder is not writable")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise McubedError(f"{parent}: exists and is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise McubedError(f"{parent}: folder is not writable")


def _same_or_inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or inside it (after resolving links)."""
    try:
        a, b = a.resolve(), b.resolve()
    except OSError:
        return False
    return a == b or b in a.parents


# --------------------------------------------------------------------------- summaries


def _one_line(text: str) -> str:
    return " ".join(str(text).split()) or "(no message)"


# --------------------------------------------------------------------------- report and view


def _print_json(data) -> None:
    json.dump(data, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------- commands
