"""mcubed.run and mcubed.make_report: the Python API that mirrors the CLI."""

from __future__ import annotations

import numpy as np
import pytest

import mcubed
from mcubed.bvh import read_bvh
from mcubed.synth.render import write_sequence
from mcubed.synth.subjects import SUBJECTS


@pytest.fixture(scope="module")
def volumes_path(tmp_path_factory):
    path, _ = write_sequence(SUBJECTS["robot_arm"](n_frames=10), tmp_path_factory.mktemp("arm"), resolution=40)
    return path


def test_run_writes_what_the_cli_writes_and_returns_the_result(volumes_path, tmp_path):
    out = tmp_path / "result"
    result = mcubed.run(volumes_path, out=out)
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoids.npz", "motion.npz", "report", "run.json",
                                                     "skeleton.bvh", "subject.glb"]
    assert result.n_frames == 10 and result.joint_positions.shape == (10, result.n_bodies, 3)
    with np.load(out / "motion.npz") as m:
        assert list(m["joint_names"]) == result.joint_names
    assert read_bvh(out / "skeleton.bvh").skeleton.names == result.joint_names
    (out / "report" / "index.html").unlink()
    assert mcubed.make_report(out) == out / "report"
    assert (out / "report" / "index.html").stat().st_size > 100_000


def test_run_on_open_volumes_without_out_writes_nothing(volumes_path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = mcubed.run(mcubed.open_volumes(volumes_path))
    assert result.n_bodies >= 1 and list(tmp_path.iterdir()) == []


def test_run_rejects_bad_input_before_any_work(tmp_path):
    with pytest.raises(mcubed.InputError, match="missing.npz"):
        mcubed.run(tmp_path / "missing.npz", out=tmp_path / "out")
    assert not (tmp_path / "out").exists()
