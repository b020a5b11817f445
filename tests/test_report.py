"""The HTML report (mcubed.report), `mcubed report` and `mcubed view`; the page in
a browser is tested in test_browser.py."""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from mcubed.bvh import bvh_axes
from mcubed.cli import main
from mcubed.report import write_report
from mcubed.report.data import MAX_VOXELS_PER_FRAME


@pytest.fixture(scope="module")
def demo(small_demo, tmp_path_factory):
    """A copy of the small demo (these tests rewrite its report)."""
    import shutil

    copy = tmp_path_factory.mktemp("report") / "human"
    shutil.copytree(small_demo, copy)
    return copy


def _page(folder: Path) -> str:
    return (folder / "report" / "index.html").read_text(encoding="utf-8")


def _payload(page: str) -> dict:
    text = re.search(r'<script type="application/json" id="mcubed-data">(.*?)</script>', page, re.S).group(1)
    return json.loads(text.replace("<\\/", "</"))


def _decode(text: str, dtype) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=np.dtype(dtype).newbyteorder("<"))


def test_demo_writes_a_self_contained_offline_page(demo):
    result = demo / "result"
    assert sorted(p.name for p in (result / "report").iterdir()) == ["LICENSE-three", "index.html"]
    page = _page(result)
    # Nothing to fetch: no http(s) address anywhere, scripts only inline or data: modules.
    assert not re.search(r"https?://", page)
    assert not re.search(r'<script[^>]+src=', page)
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S).group(1))["imports"]
    assert set(imports) == {"three", "three-core", "three/addons/controls/OrbitControls.js"}
    assert all(url.startswith("data:text/javascript;base64,") for url in imports.values())
    module = base64.b64decode(imports["three"].split(",", 1)[1]).decode()
    assert "from 'three-core'" in module and "three.core.js'" not in module


def test_viewer_data_matches_the_result(demo):
    result = demo / "result"
    data = _payload(_page(result))
    with np.load(result / "motion.npz") as m:
        names, joints, up = [str(n) for n in m["joint_names"]], m["joint_positions"], int(m["up"])
        labels, offsets = m["voxel_labels"], m["voxel_label_offsets"]
    with np.load(result / "ellipsoids.npz") as e:
        n_passes, n_paths = int(e["n_passes"]), e["parameters"].shape[1]
    t = len(joints)
    assert data["frames"] == t and data["names"] == names
    drawn = _decode(data["joints"], np.float32).reshape(t, len(names), 3)
    np.testing.assert_allclose(drawn, joints @ bvh_axes(up).T, atol=1e-5)
    assert len(data["stages"]) == n_passes + 1 and data["stages"][0]["count"] == n_paths
    assert _decode(data["stages"][0]["data"], np.float32).shape == (t * n_paths * 10,)
    vox = data["voxels"]
    counts = np.array(vox["counts"])
    assert len(counts) == t and np.all((counts > 0) & (counts <= MAX_VOXELS_PER_FRAME))
    body = _decode(vox["body"], np.int16)
    assert len(body) == counts.sum() and set(body) <= set(labels[offsets[0]:offsets[-1]])
    travel = np.linalg.norm(joints - joints[:1], axis=-1).max(axis=0)
    assert data["movingJoint"] == int(np.argmax(travel))


def test_figures_and_summary(demo):
    page = _page(demo / "result")
    pngs = re.findall(r'<img src="data:image/png;base64,([^"]+)"', page)
    assert len(pngs) == 4  # rigidity curves and integrals, ellipsoid counts, bone lengths, stage times
    for png in pngs:
        raw = base64.b64decode(png)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n" and len(raw) > 5000
    run = json.loads((demo / "result" / "run.json").read_text())
    assert run["frames"] == 16 and set(run["timings"]) >= {"surface", "matching", "labelling"}
    for text in ("16 at 25 fps", "parameters.fit.split_fraction", "run time", "passes of steps 1–3"):
        assert text in page


def test_report_command_finds_the_recorded_input_and_rewrites_atomically(demo, tmp_path, capsys):
    result = demo / "result"
    before = _page(result)
    assert "<title>mcubed demo: human</title>" in before
    assert main(["report", str(result)]) == 0
    assert capsys.readouterr().out.strip() == str(result / "report" / "index.html")
    after = _page(result)
    assert "<title>mcubed result: human/result</title>" in after
    assert _payload(after)["voxels"] is not None  # run.json's input, found beside the result
    assert _payload(after)["voxels"]["counts"] == _payload(before)["voxels"]["counts"]
    # Without an input it still works, without voxels.
    write_report(result, None, tmp_path / "bare")
    bare = (tmp_path / "bare" / "index.html").read_text()
    assert _payload(bare)["voxels"] is None and "Voxels are not shown" in bare


def test_report_and_view_errors_are_one_line(tmp_path, capsys):
    for argv in (["report", str(tmp_path / "missing")], ["report", str(tmp_path)], ["view", str(tmp_path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("mcubed: error: ") and "\n" not in err and "Traceback" not in err


def test_view_serves_the_report_on_localhost(demo):
    proc = subprocess.Popen([sys.executable, "-m", "mcubed", "view", str(demo / "result")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+/", line).group(0)
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200 and r.read().decode() == _page(demo / "result")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_run_without_report(demo, tmp_path, capsys):
    out = tmp_path / "result"
    assert main(["run", str(demo / "volumes.npz"), "--out", str(out), "--no-report", "-q", "--json"]) == 0
    files = ["ellipsoids.npz", "motion.npz", "run.json", "skeleton.bvh", "subject.glb"]
    assert sorted(p.name for p in out.iterdir()) == files
    assert json.loads(capsys.readouterr().out)["files"] == files
    # An earlier result with a report is a result folder that run may replace.
    assert main(["report", str(out), "-q"]) == 0
    assert main(["run", str(demo / "volumes.npz"), "--out", str(out), "-q"]) == 0
    assert (out / "report" / "index.html").is_file()
