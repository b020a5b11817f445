"""``DIR/report/index.html``: one self-contained, offline page about a result.

The page holds a 3D viewer (three.js, vendored in ``vendor/`` and inlined as
``data:`` modules through an import map, so the page works from ``file://``
and from `serve`), the figures of `mcubed.report.plots` as inline PNGs and a
summary table. Nothing is fetched from the network.

`write_report` builds it from a result folder (``motion.npz``,
``ellipsoids.npz``, ``run.json``); with the result's input volumes the viewer
also draws the (subsampled) surface voxels of every frame.
"""

from __future__ import annotations

import base64
import html
import json
from importlib import resources
from pathlib import Path

import numpy as np

from ..output import atomic_directory
from .data import ReportData, load_report_data, viewer_data
from .plots import (
    body_palette,
    bone_length_figure,
    ellipsoid_count_figure,
    rigidity_figure,
    timing_figure,
)

__all__ = ["render_report", "report_title", "serve", "write_report"]



def _vendor(name: str) -> str:
    return resources.files(__package__).joinpath("vendor", name).read_text(encoding="utf-8")


#: The vendored three.js release (`make vendor` records it).
THREE_VERSION = _vendor("VERSION-three").strip()


def _data_url(js: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(js.encode("utf-8")).decode()


def _import_map() -> str:
    # three.module.js imports its core by a relative path, which a data: URL
    # cannot resolve: it imports the core by a bare name the map gives instead.
    module = _vendor("three.module.js").replace("from './three.core.js'", "from 'three-core'")
    imports = {
        "three-core": _data_url(_vendor("three.core.js")),
        "three": _data_url(module),
        "three/addons/controls/OrbitControls.js": _data_url(_vendor("OrbitControls.js")),
    }
    return json.dumps({"imports": imports})


def _img(png: bytes, caption: str) -> str:
    src = "data:image/png;base64," + base64.b64encode(png).decode()
    return f'<figure><img src="{src}" alt="{html.escape(caption)}"><figcaption>{html.escape(caption)}</figcaption></figure>'


def _flat(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _summary_table(data: ReportData) -> str:
    m = data.motion
    run = data.run
    timings = run.get("timings", {})
    rows = [
        ("frames", f"{data.n_frames} at {float(m['fps']):g} fps"),
        ("grid", f"{' × '.join(str(int(s)) for s in m.get('grid_shape', []))} voxels of {float(m['voxel_size']):.4g}"),
        ("bodies", str(len(m.get("body_names", m["joint_names"])))),
        ("joints", ", ".join(str(n) for n in m["joint_names"])),
        ("passes of steps 1–3", str(int(data.ellipsoids["n_passes"]))),
        ("tracked ellipsoids", str(int(data.ellipsoids["parameters"].shape[1]))),
    ]
    if timings:
        rows.append(("run time", f"{sum(timings.values()):.2f} s "
                                 f"({1000 * sum(timings.values()) / data.n_frames:.0f} ms per frame)"))
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    params = run.get("parameters")
    if params:
        body += "".join(f"<tr><th>{html.escape(k)}</th><td><code>{html.escape(json.dumps(v))}</code></td></tr>"
                        for k, v in _flat(params, "parameters."))
    return f'<table class="summary">{body}</table>'


def _figures(data: ReportData, palette: list[str]) -> str:
    m, e = data.motion, data.ellipsoids
    fps = float(m["fps"])
    figs = []
    if int(e["n_passes"]) > 0 and e["pass0_parameters"].shape[1] > 1:
        figs.append(_img(rigidity_figure(e["pass0_parameters"], e["pass0_body"], e["pass0_integrals"],
                                         float(e["pass0_t_sp"]), fps, palette),
                         "Distance curves and rigidity integrals of the first pass (the paper's Fig. 4)"))
    if "raw_counts" in e:
        figs.append(_img(ellipsoid_count_figure(e["raw_counts"], e["splits"], e["merges"],
                                                int(e["pass0_parameters"].shape[1]), fps),
                         "Ellipsoids per frame through the split and match repairs"))
    if len(m["joint_parents"]) > 1:
        figs.append(_img(bone_length_figure(m["joint_positions"], m["joint_parents"],
                                            [str(n) for n in m["joint_names"]], fps, palette),
                         "Bone lengths over time"))
    if data.run.get("timings"):
        figs.append(_img(timing_figure(data.run["timings"]), "Time per stage"))
    return "".join(figs)


_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 0 auto; max-width: 1100px; padding: 0 16px 32px; color: #222; }
h1 { font-size: 22px; } h2 { font-size: 17px; margin-top: 28px; }
#canvas-wrap { width: 100%; height: 520px; border: 1px solid #ccc; }
#canvas-wrap canvas { display: block; }
.controls { display: flex; gap: 12px; align-items: center; flex-wrap: wrap; margin: 8px 0; }
#frame { flex: 1; min-width: 200px; }
figure { display: inline-block; margin: 8px; vertical-align: top; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 12px; color: #555; }
table.summary { border-collapse: collapse; }
table.summary th { text-align: left; padding: 2px 12px 2px 0; font-weight: 600; vertical-align: top; }
table.summary td { padding: 2px 0; }
"""


def report_title(folder: str | Path) -> str:
    """The page title for a result folder: its name, with its parent's for a
    folder called ``result`` (``human/result``)."""
    where = Path(folder).resolve()
    return f"mcubed result: {where.parent.name + '/' if where.name == 'result' else ''}{where.name}"


def render_report(data: ReportData, volumes=None, title: str | None = None, show_progress: bool = False) -> str:
    """The report page as one HTML string."""
    e = data.ellipsoids
    # Passes number their own bodies: enough colours for every numbering.
    n_colours = max([len(data.motion["joint_names"])]
                    + [int(np.max(e[k], initial=-1)) + 1 for k in e if k == "body" or k.endswith("_body")])
    palette = body_palette(n_colours)
    payload = json.dumps(viewer_data(data, volumes, palette, show=show_progress), separators=(",", ":")).replace("</", "<\\/")
    title = title or report_title(data.folder)
    viewer = resources.files(__package__).joinpath("viewer.js").read_text(encoding="utf-8")
    note = "" if volumes is not None else (
        "<p><em>Voxels are not shown: the report was made without the result's input "
        "(<code>mcubed report DIR --input INPUT</code>).</em></p>")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<link rel="icon" href="data:,">
<style>{_STYLE}</style>
<script type="importmap">{_import_map()}</script>
</head><body>
<h1>{html.escape(title)}</h1>
<section id="viewer">
<div id="canvas-wrap"></div>
<div class="controls">
<button id="play" type="button">Pause</button>
<input id="frame" type="range" min="0" max="{data.n_frames - 1}" value="0" aria-label="frame">
<span id="time"></span>
<select id="stage" aria-label="ellipsoid stage"></select>
<label><input id="show-voxels" type="checkbox" checked> voxels</label>
<label><input id="show-ellipsoids" type="checkbox" checked> ellipsoids</label>
<label><input id="show-skeleton" type="checkbox" checked> skeleton</label>
</div>
<p>Drag to orbit, scroll to zoom, right-drag to pan. Colours are bodies; the
skeleton is drawn over everything. Ellipsoids: the tracked ones that define the
bodies (final) or those of each pass of steps 1–3.</p>
{note}
</section>
<section id="summary"><h2>Summary</h2>{_summary_table(data)}</section>
<section id="plots"><h2>Figures</h2>{_figures(data, palette)}</section>
<p><small>three.js {THREE_VERSION} (MIT licence) is embedded in this page.</small></p>
<script type="application/json" id="mcubed-data">{payload}</script>
<script type="module">
{viewer}
</script>
</body></html>
"""


def write_report(result_dir: str | Path, volumes=None, out_dir: str | Path | None = None,
                 show_progress: bool = False, title: str | None = None) -> Path:
    """Write ``report/index.html`` for a result folder, atomically.

    Parameters
    ----------
    result_dir : path
        A folder written by `mcubed.export.write_result`.
    volumes : VolumeSequence, optional
        The result's input; its surface voxels are drawn in the viewer.
    out_dir : path, optional
        Where the report folder goes (default ``result_dir / "report"``).
    show_progress : bool
        A progress bar over the frames (their voxels) on stderr, when a terminal.
    title : str, optional
        The page's title (default: `report_title` of ``result_dir``).

    Returns
    -------
    Path
        The report folder.
    """
    data = load_report_data(result_dir)
    out_dir = Path(out_dir) if out_dir is not None else Path(result_dir) / "report"
    page = render_report(data, volumes, title=title, show_progress=show_progress)
    with atomic_directory(out_dir) as tmp:
        (tmp / "index.html").write_text(page, encoding="utf-8")
        (tmp / "LICENSE-three").write_text(_vendor("LICENSE-three"), encoding="utf-8")
    return out_dir


def serve(folder: str | Path, port: int = 0, host: str = "127.0.0.1", announce=print) -> None:
    """Serve a report folder over HTTP on localhost until interrupted.

    ``announce`` receives the address (``http://127.0.0.1:PORT/``) once the
    server listens.
    """
    import functools
    import http.server

    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))

    class Quiet(handler.func):  # type: ignore[misc, valid-type]
        def log_message(self, *args):  # requests are not worth a line each
            pass

    with http.server.ThreadingHTTPServer((host, port), functools.partial(Quiet, directory=str(folder))) as httpd:
        announce(f"http://{host}:{httpd.server_address[1]}/")
        httpd.serve_forever()
