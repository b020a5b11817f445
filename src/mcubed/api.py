"""The Python API that mirrors the command line: `run` is ``mcubed run``,
`make_report` is ``mcubed report``.

>>> import mcubed
>>> result = mcubed.run("volumes.npz", out="result")        # doctest: +SKIP
>>> result.n_bodies, result.joint_names                     # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["make_report", "run"]


def run(input, out=None, parameters=None, *, report: bool = True, show_progress: bool = False,
        voxel_size: float | None = None, resolution: int | None = None, fps: float | None = None,
        up: int | None = None, engine=None):
    """Find the bodies, skeleton and motion of a volume sequence, like ``mcubed run``.

    Parameters
    ----------
    input : str, Path or VolumeSequence
        Anything ``mcubed run`` reads (see the README's input contract and
        "Other input kinds"), or volumes already open.
    out : str or Path, optional
        Output folder: ``motion.npz``, ``ellipsoids.npz``, ``skeleton.bvh``,
        ``subject.glb``, ``run.json`` and ``report/``, written atomically. Without
        it nothing is written.
    parameters : mcubed.pipeline.Parameters, optional
        The defaults when not given.
    report : bool
        Write ``report/index.html`` into ``out``.
    show_progress : bool
        Progress bars on stderr (when it is a terminal).
    voxel_size, resolution, fps, up :
        For meshes and point clouds (voxelised) and files that record no frame
        rate or up axis: ``--voxel-size``, ``--resolution``, ``--fps``, ``--up``.
    engine : mcubed.parallel engine, optional
        E.g. ``DaskEngine("tcp://head:8786")`` (``--dask``).

    Returns
    -------
    mcubed.pipeline.Result
        Bodies, skeleton, joint positions, body transforms, labels, timings.

    Raises
    ------
    InputError
        For input that cannot be used (one line naming the file), before any work.
    """
    from .export import write_result
    from .inputs import VoxelOptions, open_input
    from .pipeline import Parameters
    from .pipeline import run as run_pipeline
    from .volumes import VolumeSequence

    if isinstance(input, VolumeSequence):
        volumes = input
    else:
        given = {k: v for k, v in dict(voxel_size=voxel_size, resolution=resolution, fps=fps, up=up).items()
                 if v is not None}
        volumes = open_input(Path(input), VoxelOptions(**given))
    kwargs = {} if engine is None else {"engine": engine}
    result = run_pipeline(volumes, parameters or Parameters(), show_progress=show_progress, **kwargs)
    if out is not None:
        write_result(result, out, volumes=volumes, report=report, show_progress=show_progress)
    return result


def make_report(result_dir, input=None) -> Path:
    """Write ``result_dir/report/index.html``, like ``mcubed report``; returns the
    report folder. ``input`` (a path or `VolumeSequence`) defaults to the input
    ``run.json`` records, if it is still there."""
    from .inputs import open_input
    from .report import write_report
    from .report.data import recorded_input
    from .volumes import VolumeSequence

    if input is None:
        input = recorded_input(result_dir)
    volumes = input if isinstance(input, VolumeSequence) or input is None else open_input(Path(input))
    return write_report(result_dir, volumes)
