"""Throughput of the per-frame stages with 1 and with N workers.

Runs the pipeline once on a built-in subject (to get the bodies, poses and
reference labels), then times its per-frame stages on their own, serially
and with ``--workers`` workers, serial and parallel runs alternating,
``--repeat`` rounds:

* surface: reading each frame and taking its weighted voxel sample;
* registration: the first ICP of every body in every frame (from the
  ellipsoids' poses, full iterations), with its repair sweeps, which run
  after it, their independent chains in groups side by side (their part of
  the time, with 1 and with N workers, is printed);
* re-registration: the final ICP, after the bodies were corrected;
* articulation: the bodies registered again with their joints held (only
  where the subject has bodies to re-register, e.g. the quadruped);
* skeleton: the whole of step 4 on the registered bodies (`pipeline.
  articulate`: joints, the pose reliability passes, the tracking of fast and
  lost bodies, whose anchored and free trackings run side by side, and the
  articulation above);
* labelling: a body for every occupied voxel of every frame.

The engines (``--engine``): ``threads``, the default, which hands the stages
marked GIL-bound (all of these) to forked processes; ``processes`` for every
stage; ``plain-threads``, threads for every stage (what the stages would get
without the hand-over). Several engines,
comma-separated, run in the same rounds, each against the same serial run.

Usage::

    python benchmarks/bench_workers.py [--subject human] [--resolution 128] [--frames 90] [--workers 2]
    python benchmarks/bench_workers.py --subject quadruped --engine plain-threads
    python benchmarks/bench_workers.py --engine threads,plain-threads   # engines in the same rounds
    python benchmarks/bench_workers.py --machine     # what the cores give, without mcubed

The results of the stages do not depend on the number of workers (checked here).

``--machine`` measures the ceiling instead: the kinds of work the stages are made
of (KD-tree queries of a voxel surface, many small NumPy operations, plain
Python arithmetic), each run by one process and then by ``--workers`` separate
processes at once, the same work in each; no GIL is shared, so what is left of
the ideal speed-up is what the cores and their shared caches and memory allow.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np
from stage_calls import run_capturing
from threadpoolctl import threadpool_limits

from mcubed import pipeline, registration
from mcubed.neighbours import SurfaceTree
from mcubed.parallel import Processes, Threads
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence


class _PlainThreads(Threads):
    """Threads for every stage, GIL-bound or not."""

    def map(self, fn, items, gil_bound=False, **shared):
        return super().map(fn, items, **shared)


class _RepairPart:
    """Time spent in the registration's repair sweeps (`registration._repair`),
    which run after the frames are registered, their independent chains in
    groups side by side: the part of a registration stage that more workers
    than groups cannot speed up."""

    def __init__(self):
        self.seconds = 0.0
        self._real = registration._repair

    def __enter__(self) -> "_RepairPart":
        def timed(*a, **k):
            start = time.perf_counter()
            try:
                return self._real(*a, **k)
            finally:
                self.seconds += time.perf_counter() - start
        registration._repair = timed
        return self

    def __exit__(self, *exc) -> None:
        registration._repair = self._real


def _timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def _kd_queries(rounds: int) -> None:
    rng = np.random.default_rng(0)
    surface = np.round(rng.uniform(0, 100, (5600, 3)))  # a frame's surface voxels, roughly
    queries = surface[rng.choice(len(surface), 2800)] + rng.normal(0, 0.5, (2800, 3))
    tree = SurfaceTree(surface)
    for _ in range(rounds):
        tree.query(queries)


def _small_numpy(rounds: int) -> None:
    x = np.random.default_rng(0).normal(size=(16, 250, 3))  # padded body templates
    for _ in range(rounds * 30):
        x = 0.5 * (x * 1.5 + 0.3)


def _python(rounds: int) -> None:
    total = 0
    for i in range(rounds * 20000):
        total += i * i


def machine(workers: int, repeat: int) -> int:
    """Speed-up of ``workers`` processes doing the same work at once over one."""
    kinds = {"KD-tree queries": (_kd_queries, 300), "small NumPy calls": (_small_numpy, 1500),
             "Python arithmetic": (_python, 150)}
    print(f"{workers} processes at once against one, the same work in each; medians of {repeat}")
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(workers) as pool:
        pool.map(int, range(workers))  # started
        for name, (fn, rounds) in kinds.items():
            ratios = []
            for _ in range(repeat):
                one, _ = _timed(lambda: [fn(rounds) for _ in range(workers)])
                many, _ = _timed(lambda: pool.map(fn, [rounds] * workers, chunksize=1))
                ratios.append(one / many)
            print(f"  {name:18s} speed-up {np.median(ratios):4.2f}x (ideal {workers})")
    return 0


ENGINES = {"threads": Threads, "processes": Processes, "plain-threads": _PlainThreads}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default="human", choices=sorted(SUBJECTS))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--engine", default="threads",
                    help="what runs the per-frame tasks: threads, processes or plain-threads "
                         "(mcubed.parallel; plain-threads: no hand-over of GIL-bound stages to "
                         "processes); several, comma-separated, are compared in the same rounds")
    ap.add_argument("--machine", action="store_true",
                    help="measure what the cores give for the stages' kinds of work, without mcubed")
    args = ap.parse_args(argv)
    if args.machine:
        return machine(args.workers, args.repeat)
    names = args.engine.split(",")
    unknown = [n for n in names if n not in ENGINES]
    if unknown:
        ap.error(f"unknown engine {unknown[0]!r} (choose from {', '.join(ENGINES)})")

    occ, grid, _ = render_sequence(SUBJECTS[args.subject](n_frames=args.frames), resolution=args.resolution)
    volumes = VolumeSequence.from_array(occ, grid, source=args.subject)
    captured = run_capturing(volumes, ("register_sequence", "register_articulated", "articulate", "label_voxels"))
    real = {name: getattr(pipeline, name) for name in captured}
    working = pipeline.working_volumes(volumes, pipeline.Parameters().max_extent)

    def registration(call):
        a, k, _ = call
        return lambda e: real["register_sequence"](*a, **{**k, "engine": e})[0].rotations

    lab_args = captured["label_voxels"][0][0]
    stages = {
        "surface": lambda e: pipeline.sample_sequence(working, pipeline._Timer(), False, e)[0].points,
        "registration": registration(captured["register_sequence"][0]),
        "re-registration": registration(captured["register_sequence"][-1]),
    }
    # A subject whose joints agree already has no bodies to re-register: the
    # stage handed back the motion it was given, and is not timed.
    articulated = captured["register_articulated"]
    art_args, art_kwargs, out = articulated[0] if articulated else (None, None, None)
    if art_args is not None and out is not art_args[2]:
        stages["articulation"] = lambda e: real["register_articulated"](
            *art_args, **{**art_kwargs, "engine": e}).rotations
    skel_args = captured["articulate"][0][0]
    stages["skeleton"] = lambda e: real["articulate"](*skel_args[:3], e, False)[1].rotations
    stages["labelling"] = lambda e: real["label_voxels"](*lab_args[:4], e)[0]
    print(f"{args.subject} at {args.resolution}³, {args.frames} frames; ms per frame, 1 worker against "
          f"{args.workers} ({', '.join(names)}), runs alternated; medians of {args.repeat}")
    # Serial and parallel runs alternate, all stages in each round, and the
    # speed-ups are medians of each round's ratios: this shared machine's speed
    # drifts between runs more than the stages (or the engines) differ.
    one = {stage: [] for stage in stages}
    many = {(engine, stage): [] for engine in names for stage in stages}
    serial = {stage: [] for stage in stages}
    repair_n = {key: [] for key in many}
    same = dict.fromkeys(many, True)
    for _ in range(args.repeat):
        for stage, run_stage in stages.items():
            with _RepairPart() as part:
                t1, out1 = _timed(lambda: run_stage(Threads(1)))
            serial[stage].append(part.seconds)
            one[stage].append(t1)
            for engine in names:
                with _RepairPart() as part:
                    tn, outn = _timed(lambda: run_stage(ENGINES[engine](args.workers)))
                many[engine, stage].append(tn)
                repair_n[engine, stage].append(part.seconds)
                same[engine, stage] &= (all(np.array_equal(a, b) for a, b in zip(out1, outn))
                                        if isinstance(out1, list) else bool(np.array_equal(out1, outn)))
    ms = 1000.0 / args.frames
    total_1 = np.sum(list(one.values()), axis=0)
    for engine in names:
        if len(names) > 1:
            print(f" {engine}:")
        for stage in stages:
            t1, tn = np.array(one[stage]), np.array(many[engine, stage])
            part, part_n = np.median(serial[stage]), np.median(repair_n[engine, stage])
            note = f"  (repair sweeps {ms * part:.2f} -> {ms * part_n:.2f})" if part > 0 else ""
            print(f"  {stage:15s} {ms * np.median(t1):6.2f} -> {ms * np.median(tn):6.2f}  "
                  f"speed-up {np.median(t1 / tn):4.2f}x  identical results: {same[engine, stage]}{note}")
        total_n = np.sum([many[engine, stage] for stage in stages], axis=0)
        print(f"  {'all':15s} {ms * np.median(total_1):6.2f} -> {ms * np.median(total_n):6.2f}  "
              f"speed-up {np.median(total_1 / total_n):4.2f}x")
    return 0


if __name__ == "__main__":
    # As in `mcubed.pipeline.run`: one BLAS thread, the workers are the parallelism.
    with threadpool_limits(limits=1, user_api="blas"):
        raise SystemExit(main())
