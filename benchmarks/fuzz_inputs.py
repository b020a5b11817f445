"""Fuzz the input readers: damaged files of every kind must give a clean error.

Writes one small valid file of each input kind (contract .npz, NRRD, NIfTI,
binvox, PNG slice folders, multi-page TIFFs, mesh .npz, OBJ and PLY mesh frames,
point-cloud .npz), then tries many
damaged copies (truncated, bytes overwritten, bytes inserted), each opened with
`mcubed.inputs.open_input` and every frame read. Each attempt ends in one of:

* ``accepted``: the damage left a readable input (e.g. a changed voxel value);
* ``clean error``: an `InputError` (the one-line message the CLI prints);
* ``crash``: any other exception, a bug;
* ``hang``: longer than ``--timeout`` seconds, a bug.

Usage::

    python benchmarks/fuzz_inputs.py [--cases 2000] [--seed 0] [--timeout 10]

Exits non-zero if any attempt crashed or hung. The same seed gives the same
cases (`tests/test_inputs.py` runs a short fixed-seed round).
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import traceback
from collections import Counter
from pathlib import Path

import numpy as np

from mcubed.errors import InputError
from mcubed.inputs import VoxelOptions, open_input

KINDS = ("volumes.npz", "a.nrrd", "a.nii", "a.binvox", "slices.png", "stack.tif", "mesh.npz", "obj", "ply",
         "points.npz")


def write_valid(kind: str, folder: Path) -> Path:
    """One small valid input of ``kind`` in ``folder``; returns the path to open."""
    import nibabel
    import nrrd
    import trimesh

    occ = np.zeros((2, 6, 7, 8), np.uint8)
    occ[:, 1:4, 2:5, 3:6] = 1
    occ[1, 5, 6, 7] = 1
    if kind == "volumes.npz":
        path = folder / "v.npz"
        np.savez(path, occupancy=occ.astype(bool), origin=np.zeros(3), voxel_size=1.0)
    elif kind == "a.nrrd":
        path = folder / "a.nrrd"
        nrrd.write(str(path), np.moveaxis(occ, 0, 3), {"spacings": [1.0, 1.0, 1.0, np.nan]})
    elif kind == "a.nii":
        path = folder / "a.nii"
        nibabel.save(nibabel.Nifti1Image(np.moveaxis(occ, 0, 3), np.eye(4)), str(path))
    elif kind == "a.binvox":
        path = folder / "frames"
        path.mkdir()
        for t in range(2):
            flat = occ[t, :6, :6, :6].transpose(0, 2, 1).ravel()
            runs = []
            for value in flat:
                if runs and runs[-2] == value and runs[-1] < 255:
                    runs[-1] += 1
                else:
                    runs += [int(value), 1]
            (path / f"{t}.binvox").write_bytes(b"#binvox 1\ndim 6 6 6\ntranslate 0 0 0\nscale 6\ndata\n"
                                               + bytes(runs))
    elif kind in ("slices.png", "stack.tif"):
        import json

        import imageio.v3 as iio
        import tifffile

        path = folder / "slices"
        path.mkdir()
        (path / "grid.json").write_text(json.dumps({"origin": [0, 0, 0], "voxel_size": 1.0}))
        for t in range(2):
            planes = np.transpose(occ[t], (2, 1, 0)) * 255  # [z, y, x]
            if kind == "stack.tif":
                tifffile.imwrite(path / f"{t}.tif", planes)
                continue
            (path / f"{t}").mkdir()
            for k, plane in enumerate(planes):
                iio.imwrite(path / f"{t}" / f"{k}.png", plane)
    elif kind == "mesh.npz":
        path = folder / "m.npz"
        box = trimesh.creation.box()
        np.savez(path, vertices=np.stack([box.vertices, box.vertices + 0.2]), faces=box.faces)
    elif kind in ("obj", "ply"):
        path = folder / "meshes"
        path.mkdir()
        for t in range(2):
            box = trimesh.creation.box()
            box.apply_translation([0.2 * t, 0.0, 0.0])
            box.export(path / f"{t}.{kind}")
    else:
        path = folder / "p.npz"
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(400, 3))
        pts /= np.linalg.norm(pts, axis=1, keepdims=True)
        np.savez(path, points=np.concatenate([pts, pts + 0.1]), point_offsets=np.array([0, 400, 800]))
    return path


def damage(data: bytes, rng: np.random.Generator) -> bytes:
    """A damaged copy: truncated, some bytes overwritten, or bytes inserted."""
    how = rng.integers(3)
    n = len(data)
    if how == 0 or n < 2:
        return data[: int(rng.integers(0, max(n, 1)))]
    buf = bytearray(data)
    if how == 1:
        for _ in range(int(rng.integers(1, 9))):
            i = int(rng.integers(n))
            buf[i] = int(rng.integers(256))
        return bytes(buf)
    i = int(rng.integers(n))
    return bytes(buf[:i]) + rng.integers(0, 256, int(rng.integers(1, 17)), dtype=np.uint8).tobytes() + bytes(buf[i:])


class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout()


def attempt(path: Path, timeout: float) -> tuple[str, str]:
    """Open and read everything; returns (outcome, detail)."""
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        seq = open_input(path, VoxelOptions(resolution=16))
        for t in range(seq.n_frames):
            seq.frame(t)
        return "accepted", ""
    except InputError as exc:
        msg = str(exc)
        return ("clean error", msg) if "\n" not in msg else ("crash", f"multi-line message: {msg!r}")
    except _Timeout:
        return "hang", ""
    except Exception as exc:  # noqa: BLE001 - any other exception is the finding
        return "crash", f"{type(exc).__name__}: {exc} | {traceback.format_exc(limit=-2).splitlines()[-3:]}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def fuzz(cases: int, seed: int, timeout: float, verbose: bool = False) -> Counter:
    """Run ``cases`` damaged inputs (spread over the kinds); returns the counts by
    (kind, outcome) and prints every crash or hang."""
    rng = np.random.default_rng(seed)
    counts: Counter = Counter()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i in range(cases):
            kind = KINDS[i % len(KINDS)]
            case = tmp / f"case{i}"
            case.mkdir()
            path = write_valid(kind, case)
            files = sorted(p for p in ([path] if path.is_file() else path.rglob("*")) if p.is_file())
            target = files[int(rng.integers(len(files)))]
            target.write_bytes(damage(target.read_bytes(), rng))
            outcome, detail = attempt(path, timeout)
            counts[(kind, outcome)] += 1
            if outcome in ("crash", "hang") or verbose:
                print(f"case {i} {kind} {outcome}: {detail}", file=sys.stderr)
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds before an attempt counts as a hang")
    ap.add_argument("--verbose", action="store_true", help="print every outcome")
    args = ap.parse_args(argv)
    counts = fuzz(args.cases, args.seed, args.timeout, args.verbose)
    total = Counter()
    for (kind, outcome), n in sorted(counts.items()):
        total[outcome] += n
    for kind in KINDS:
        row = {o: counts[(kind, o)] for o in ("accepted", "clean error", "crash", "hang")}
        print(f"{kind:12s} " + "  ".join(f"{o} {n}" for o, n in row.items()))
    print(f"all          {args.cases} damaged inputs: " + ", ".join(f"{o} {total[o]}" for o in
                                                                  ("accepted", "clean error", "crash", "hang")))
    return 1 if total["crash"] or total["hang"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
