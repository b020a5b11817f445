"""``mcubed report`` and ``mcubed view``: the HTML report of a result."""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

from ..errors import McubedError
from .options import _add_voxel_flags, _int_at_least, _voxel_options

_REPORT_EXAMPLES = """\
examples:
  mcubed report result/                              # result/report/index.html
  mcubed report out/demo/human/result --input out/demo/human/volumes.npz
  mcubed view result/                                # then open the printed address

The report is one self-contained HTML page (three.js embedded, no network): a
3D viewer with a timeline (voxels, the ellipsoids of each stage coloured by
body, the skeleton), the distance curves and rigidity integrals against T_sp,
ellipsoids per frame through the repairs, bone lengths, time per stage and a
summary table. 'mcubed run' and 'mcubed demo' write it unless --no-report.
"""

_VIEW_EXAMPLES = """\
examples:
  mcubed view result/                 # serves result/report/ on http://127.0.0.1:PORT/
  mcubed view result/report --port 8000

Serves the report on localhost only and prints its address; Ctrl-C stops it.
"""


def _add_report_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-report", action="store_true",
                   help="do not write report/index.html (the HTML report) into the result")


def _add_report_commands(sub, common) -> None:
    rep = sub.add_parser(
        "report", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="write the HTML report of a result folder",
        description=textwrap.fill(
            "Write DIR/report/index.html, a self-contained offline page about the "
            "result in DIR: 3D viewer with timeline, figures and summary."),
        epilog=_REPORT_EXAMPLES,
    )
    rep.add_argument("result", metavar="DIR", help="a result folder written by 'mcubed run'")
    rep.add_argument("--input", metavar="INPUT",
                     help="the run's input, whose surface voxels the viewer draws (default: "
                          "the input run.json records, if it is still there)")
    rep.add_argument("--quiet", "-q", action="store_true", help="do not print the report's path")
    _add_voxel_flags(rep)
    rep.set_defaults(func=cmd_report)
    view = sub.add_parser(
        "view", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="serve a result's HTML report on localhost",
        description="Serve DIR/report (or DIR, if it holds index.html) over HTTP on 127.0.0.1.",
        epilog=_VIEW_EXAMPLES,
    )
    view.add_argument("result", metavar="DIR", help="a result folder, or its report folder")
    view.add_argument("--port", type=_int_at_least(0, 65535), metavar="N", default=0,
                      help="port to listen on (default: any free port)")
    view.set_defaults(func=cmd_view)


def cmd_report(args: argparse.Namespace) -> int:
    from ..inputs import open_input
    from ..report import write_report
    from ..report.data import recorded_input

    result_dir = Path(args.result)
    source = Path(args.input) if args.input else recorded_input(result_dir)
    volumes = open_input(source, _voxel_options(args)) if source is not None else None
    out = write_report(result_dir, volumes, show_progress=not args.quiet)
    if not args.quiet:
        print(out / "index.html")
    return 0


def report_folder(path: Path) -> Path:
    """The report folder of a result folder (or the folder itself if it is one)."""
    from ..errors import InputError

    if (path / "index.html").is_file():
        return path
    if (path / "report" / "index.html").is_file():
        return path / "report"
    if not path.is_dir():
        raise InputError(path, "no such folder")
    raise InputError(path, "holds no report (index.html); write one with 'mcubed report DIR'")


def cmd_view(args: argparse.Namespace) -> int:
    from ..report import serve

    folder = report_folder(Path(args.result))

    def announce(url: str) -> None:
        print(f"serving {folder} at {url} (Ctrl-C to stop)", flush=True)

    try:
        serve(folder, port=args.port, announce=announce)
    except OSError as exc:
        raise McubedError(f"port {args.port}: cannot listen ({exc.strerror or exc})") from None
    except KeyboardInterrupt:
        return 0
    return 0
