"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest

from mcubed.cli import main


@pytest.fixture(scope="session")
def small_demo(tmp_path_factory):
    """`mcubed demo` of a short, small human (64³, 16 frames; a few seconds):
    the folder holding volumes.npz, ground_truth.npz and result/ (with
    subject.glb and report/)."""
    out = tmp_path_factory.mktemp("small_demo")
    assert main(["demo", "--out", str(out), "--subjects", "human", "--resolution", "64", "--frames", "16",
                 "--quiet"]) == 0
    return out / "human"
