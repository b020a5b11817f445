"""The command line: subcommands, summaries, and one-line errors on bad input.

Every bad input must give one line on stderr that names the problem, a non-zero
exit status, no traceback and no output folder (not even a hidden partial one).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcubed.cli import main
from mcubed.volumes import Grid, save_volumes

SHAPE = (20, 20, 20)
T = 4


def _occupancy() -> np.ndarray:
    """A small two-part subject: a fixed block and a bar sliding along it."""
    occ = np.zeros((T,) + SHAPE, dtype=bool)
    for t in range(T):
        occ[t, 4:12, 4:12, 4:12] = True
        occ[t, 12:16, 6 + t : 9 + t, 6:10] = True
    return occ


def _grid() -> Grid:
    return Grid(SHAPE, (0.0, 0.0, 0.0), 0.02, fps=25.0, up=2)


@pytest.fixture
def good_npz(tmp_path) -> Path:
    path = tmp_path / "good.npz"
    save_volumes(path, _occupancy(), _grid())
    return path


def _folder(path: Path, frames, meta=None) -> Path:
    path.mkdir()
    (path / "grid.json").write_text(json.dumps(meta or {"origin": [0, 0, 0], "voxel_size": 0.02}))
    for t, f in enumerate(frames):
        np.save(path / f"frame{t:04d}.npy", f)
    return path


# --------------------------------------------------------------------------- bad inputs


def _bad_inputs(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (input path, a word the error message must contain)."""
    occ = _occupancy()
    grid = _grid()
    cases: dict[str, tuple[Path, str]] = {}

    def npz(name, **arrays):
        p = tmp / f"{name}.npz"
        np.savez(p, **arrays)
        return p

    base = dict(origin=np.zeros(3), voxel_size=0.02)
    p = tmp / "empty.npz"
    save_volumes(p, np.zeros_like(occ), grid)
    cases["all_false"] = (p, "empty")
    empty_frame = occ.copy()
    empty_frame[0] = False  # a later empty frame is bridged (tests/test_robustness.py)
    p = tmp / "empty_first_frame.npz"
    save_volumes(p, empty_frame, grid)
    cases["empty_first_frame"] = (p, "frame 0")
    p = tmp / "single_frame.npz"
    save_volumes(p, occ[:1], grid)
    cases["single_frame"] = (p, "one frame")
    cases["nan_origin"] = (npz("nan_origin", occupancy=occ, origin=np.array([0.0, np.nan, 0.0]),
                               voxel_size=0.02), "origin")
    cases["inf_voxel_size"] = (npz("inf_voxel", occupancy=occ, origin=np.zeros(3), voxel_size=np.inf),
                               "voxel_size")
    cases["negative_voxel_size"] = (npz("neg_voxel", occupancy=occ, origin=np.zeros(3), voxel_size=-1.0),
                                    "voxel_size")
    cases["bad_up"] = (npz("bad_up", occupancy=occ, up=5, **base), "up")
    cases["missing_key"] = (npz("missing", occupancy=occ, voxel_size=0.02), "origin")
    cases["missing_occupancy"] = (npz("no_occ", **base), "occupancy")
    cases["float_dtype"] = (npz("float", occupancy=occ.astype(np.float32), **base), "float32")
    cases["complex_dtype"] = (npz("complex", occupancy=occ.astype(complex), **base), "complex")
    cases["three_d"] = (npz("three_d", occupancy=occ[0], **base), "4-D")
    good = tmp / "for_truncation.npz"
    save_volumes(good, occ, grid)
    raw = good.read_bytes()
    p = tmp / "truncated.npz"
    p.write_bytes(raw[: len(raw) // 2])
    cases["truncated_npz"] = (p, "truncated")
    p = tmp / "zero_bytes.npz"
    p.write_bytes(b"")
    cases["zero_byte_npz"] = (p, "npz")
    p = tmp / "npy_renamed.npz"
    with open(p, "wb") as fh:
        np.save(fh, occ)
    cases["npy_named_npz"] = (p, "npz")
    cases["nonexistent"] = (tmp / "does_not_exist.npz", "no such")
    p = tmp / "volumes.txt"
    p.write_text("not volumes")
    cases["wrong_extension"] = (p, "unknown input kind")
    p = tmp / "one_frame.npy"
    np.save(p, occ[0])
    cases["single_npy_file"] = (p, "folder")
    frames = list(occ)
    cases["folder_different_shapes"] = (
        _folder(tmp / "shapes", frames[:2] + [np.zeros((20, 20, 19), bool)]), "differs")
    trunc = _folder(tmp / "truncated_frames", frames)
    f1 = trunc / "frame0001.npy"
    f1.write_bytes(f1.read_bytes()[:-50])
    cases["folder_truncated_npy"] = (trunc, "truncated")
    bad_header = _folder(tmp / "bad_header", frames)
    (bad_header / "frame0002.npy").write_bytes(b"\x93NUMPY garbage")
    cases["folder_corrupt_npy"] = (bad_header, "frame0002")
    cases["folder_no_grid_json"] = (_folder(tmp / "no_json", frames), "grid.json")
    (tmp / "no_json" / "grid.json").unlink()
    cases["folder_nan_origin"] = (
        _folder(tmp / "nan_json", frames, {"origin": [0, float("nan"), 0], "voxel_size": 0.02}), "origin")
    cases["folder_missing_key"] = (_folder(tmp / "no_voxel", frames, {"origin": [0, 0, 0]}), "voxel_size")
    cases["folder_bad_shape_meta"] = (
        _folder(tmp / "bad_shape", frames, {"origin": [0, 0, 0], "voxel_size": 1, "shape": 5}), "shape")
    cases["folder_float_frames"] = (_folder(tmp / "floats", [f.astype(float) for f in frames]), "float64")
    cases["folder_no_frames"] = (_folder(tmp / "no_frames", []), "no frames")
    cases["folder_single_frame"] = (_folder(tmp / "single", frames[:1]), "one frame")
    cases["folder_all_empty"] = (_folder(tmp / "all_empty", [np.zeros(SHAPE, bool)] * 3), "empty")
    p = tmp / "bad_json"
    _folder(p, frames)
    (p / "grid.json").write_text("{not json")
    cases["folder_bad_json"] = (p, "JSON")
    return cases


BAD_CASES = [
    "all_false", "empty_first_frame", "single_frame", "nan_origin", "inf_voxel_size",
    "negative_voxel_size", "bad_up", "missing_key", "missing_occupancy", "float_dtype",
    "complex_dtype", "three_d", "truncated_npz", "zero_byte_npz", "npy_named_npz", "nonexistent",
    "wrong_extension", "single_npy_file", "folder_different_shapes", "folder_truncated_npy",
    "folder_corrupt_npy", "folder_no_grid_json", "folder_nan_origin", "folder_missing_key",
    "folder_bad_shape_meta", "folder_float_frames", "folder_no_frames", "folder_single_frame",
    "folder_all_empty", "folder_bad_json",
]


def _assert_one_line_error(err: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got: {err!r}"
    line = lines[0]
    assert line.startswith("mcubed: error: "), line
    assert "Traceback" not in err
    for w in words:
        assert w.lower() in line.lower(), f"{w!r} not in {line!r}"
    return line


def _no_output(out: Path) -> None:
    assert not out.exists()
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert not leftovers, leftovers


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_is_one_line_error_and_no_output(tmp_path, capsys, case):
    cases = _bad_inputs(tmp_path)
    assert set(cases) == set(BAD_CASES)
    path, word = cases[case]
    out = tmp_path / "out"
    rc = main(["run", str(path), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 2
    line = _assert_one_line_error(captured.err, word)
    assert path.name in line  # the message names the file at fault
    assert captured.out == ""
    _no_output(out)


@pytest.mark.parametrize("option, value, word", [
    ("--split-fraction", "2", "between 0 and 1"),
    ("--split-fraction", "0", "between 0 and 1"),
    ("--split-fraction", "abc", "number"),
    ("--merge-fraction", "-0.1", "between 0 and 1"),
    ("--max-levels", "-1", "between 0 and 20"),
    ("--max-levels", "2.5", "integer"),
    ("--min-points", "0", "at least 1"),
    ("--t-sp", "0", "positive"),
    ("--t-sp", "nan", "finite"),
    ("--noise-factor", "-3", "positive"),
    ("--min-error-voxels", "-1", "negative"),
    ("--matching", "greedy", "invalid choice"),
    ("--grouping", "kmeans", "invalid choice"),
    ("--curve", "spline", "invalid choice"),
    ("--joints", "magic", "invalid choice"),
])
def test_bad_option_values(tmp_path, capsys, good_npz, option, value, word):
    out = tmp_path / "out"
    rc = main(["run", str(good_npz), "--out", str(out), option, value])
    captured = capsys.readouterr()
    assert rc == 2
    _assert_one_line_error(captured.err, option, word)
    _no_output(out)


@pytest.mark.parametrize("argv, word", [
    (["run", "x.npz"], "--out"),
    (["run"], "INPUT"),
    (["frobnicate"], "invalid choice"),
    (["demo", "--subjects", "dragon"], "dragon"),
    (["demo", "--resolution", "4"], "resolution"),
    (["demo", "--frames", "1"], "frames"),
    (["evaluate", "only_one_arg"], "GROUND_TRUTH"),
])
def test_bad_command_lines(tmp_path, capsys, monkeypatch, argv, word):
    monkeypatch.chdir(tmp_path)
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 2
    _assert_one_line_error(captured.err, word)
    assert not (tmp_path / "out").exists()


def test_bad_input_through_a_real_process(tmp_path):
    """The installed entry point: exit status, one line, no traceback, no folder."""
    bad = tmp_path / "nan.npz"
    np.savez(bad, occupancy=_occupancy(), origin=np.array([np.nan, 0, 0]), voxel_size=0.02)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    proc = subprocess.run([sys.executable, "-m", "mcubed", "run", str(bad), "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == ""
    line = _assert_one_line_error(proc.stderr, "nan.npz", "origin")
    assert "finite" in line
    _no_output(out)
    # A bad option value, in a real process too.
    proc = subprocess.run([sys.executable, "-m", "mcubed", "run", str(bad), "--out", str(out),
                           "--split-fraction", "2"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2
    _assert_one_line_error(proc.stderr, "--split-fraction")
    _no_output(out)


# --------------------------------------------------------------------------- run


def test_run_writes_outputs_and_prints_summary(tmp_path, capsys, good_npz):
    out = tmp_path / "result"
    rc = main(["run", str(good_npz), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoids.npz", "motion.npz", "report", "run.json",
                                                     "skeleton.bvh", "subject.glb"]
    text = captured.out
    assert f"{T} frames" in text
    assert "bodies" in text and "joints" in text and "(root)" in text
    for stage in ("surface", "matching", "identification", "labelling", "total"):
        assert stage in text
    assert "ms/frame" in text
    with np.load(out / "motion.npz") as m:
        n_b = len(m["body_names"])
    assert f"bodies  {n_b}" in text


def test_run_json_summary(tmp_path, capsys, good_npz):
    out = tmp_path / "result"
    assert main(["run", str(good_npz), "--out", str(out), "--json", "--no-iterative",
                 "--matching", "paper", "--grouping", "seed", "--curve", "paper",
                 "--joints", "paper", "--split-fraction", "0.05"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == T
    assert summary["grid_shape"] == list(SHAPE)
    assert summary["n_bodies"] == len(summary["bodies"]) == summary["n_joints"]
    assert [j["parent"] for j in summary["joints"]].count(None) == 1
    assert set(summary["stages"]) >= {"surface", "split", "merge", "matching", "identification"}
    for v in summary["stages"].values():
        assert v["seconds"] >= 0 and v["ms_per_frame"] == pytest.approx(1000 * v["seconds"] / T)
    assert summary["total_seconds"] >= sum(v["seconds"] for v in summary["stages"].values()) * 0.99


def test_run_options_reach_the_parameters():
    from mcubed.cli import build_parser, parameters_from_args

    args = build_parser().parse_args([
        "run", "x.npz", "--out", "o", "--split-fraction", "0.03", "--merge-fraction", "0.04",
        "--min-error-voxels", "0.5", "--max-levels", "5", "--min-points", "20", "--surface-fit",
        "--matching", "paper", "--match-iterations", "2", "--grouping", "seed", "--curve", "paper",
        "--noise-factor", "4", "--t-sp", "1.5", "--no-iterative", "--max-depth", "2",
        "--no-refine", "--no-tracking", "--no-articulation", "--joints", "paper"])
    p = parameters_from_args(args)
    assert (p.fit.split_fraction, p.fit.merge_fraction, p.fit.min_error_voxels) == (0.03, 0.04, 0.5)
    assert (p.fit.max_levels, p.fit.min_points, p.fit.solid) == (5, 20, False)
    assert (p.match.method, p.match.iterations) == ("paper", 2)
    assert (p.identify.grouping, p.identify.curve) == ("seed", "paper")
    assert (p.identify.noise_factor, p.identify.t_sp) == (4.0, 1.5)
    assert (p.iterative, p.max_depth, p.refine.enabled, p.joints) == (False, 2, False, "paper")
    assert not p.tracking.enabled and not p.articulation.enabled
    assert parameters_from_args(build_parser().parse_args(["run", "x", "--out", "o"])).refine.hidden
    plain = parameters_from_args(build_parser().parse_args(["run", "x", "--out", "o", "--no-hidden-parts"]))
    assert not plain.refine.hidden and plain.refine.enabled
    spun = parameters_from_args(build_parser().parse_args(["run", "x", "--out", "o", "--no-steady-spins"]))
    assert not spun.spins.enabled and spun.tracking.enabled
    if hasattr(p, "workers"):
        args = build_parser().parse_args(["run", "x", "--out", "o", "--workers", "1"])
        assert parameters_from_args(args).workers == 1
    # No option: exactly the library defaults.
    from mcubed.pipeline import Parameters

    assert parameters_from_args(build_parser().parse_args(["run", "x", "--out", "o"])) == Parameters()


def test_run_quiet_prints_nothing_and_folder_input_works(tmp_path, capsys):
    folder = _folder(tmp_path / "frames", list(_occupancy()))
    out = tmp_path / "result"
    assert main(["run", str(folder), "--out", str(out), "--quiet"]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    assert (out / "skeleton.bvh").is_file()


def test_run_replaces_an_earlier_result_but_refuses_other_folders(tmp_path, capsys, good_npz):
    out = tmp_path / "result"
    assert main(["run", str(good_npz), "--out", str(out), "--quiet"]) == 0
    first = (out / "motion.npz").read_bytes()
    assert main(["run", str(good_npz), "--out", str(out), "--quiet"]) == 0
    assert (out / "motion.npz").read_bytes() == first  # deterministic, replaced in place
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("do not delete")
    capsys.readouterr()
    assert main(["run", str(good_npz), "--out", str(precious)]) == 2
    _assert_one_line_error(capsys.readouterr().err, "precious", "thesis.tex")
    assert (precious / "thesis.tex").read_text() == "do not delete"
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["run", str(good_npz), "--out", str(a_file)]) == 2
    _assert_one_line_error(capsys.readouterr().err, "not a folder")
    # The output may not replace the input folder.
    folder = _folder(tmp_path / "frames", list(_occupancy()))
    assert main(["run", str(folder), "--out", str(folder)]) == 2
    _assert_one_line_error(capsys.readouterr().err, "frames")
    assert len(list(folder.glob("*.npy"))) == T


def test_internal_error_is_one_line_and_debug_shows_traceback(tmp_path, capsys, monkeypatch, good_npz):
    import mcubed.pipeline

    def boom(*args, **kwargs):
        raise RuntimeError("something broke\nover two lines")

    monkeypatch.setattr(mcubed.pipeline, "run", boom)
    out = tmp_path / "out"
    assert main(["run", str(good_npz), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "mcubed: internal error: RuntimeError: something broke over two lines "
        "(run with --debug for the traceback)"]
    _no_output(out)
    assert main(["run", str(good_npz), "--out", str(out), "--debug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "boom" in err
    assert err.strip().splitlines()[-1].startswith("mcubed: internal error: RuntimeError")


def test_keyboard_interrupt_during_run_leaves_nothing(tmp_path, capsys, monkeypatch, good_npz):
    import mcubed.pipeline

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mcubed.pipeline, "run", interrupted)
    out = tmp_path / "out"
    assert main(["run", str(good_npz), "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["mcubed: interrupted; no output written"]
    _no_output(out)


def test_interrupt_while_writing_leaves_no_partial_folder(tmp_path, capsys, monkeypatch, good_npz):
    import mcubed.export

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mcubed.export, "write_bvh", interrupted)  # after both .npz are written
    out = tmp_path / "out"
    assert main(["run", str(good_npz), "--out", str(out)]) == 130
    assert "interrupted" in capsys.readouterr().err
    _no_output(out)


def test_help_and_version(capsys):
    assert main(["--help"]) == 0
    assert "run" in capsys.readouterr().out
    for cmd in ("run", "demo", "evaluate"):
        assert main([cmd, "--help"]) == 0
        text = capsys.readouterr().out
        assert "examples:" in text and f"mcubed {cmd}" in text
    assert main(["--version"]) == 0
    assert "mcubed" in capsys.readouterr().out


# --------------------------------------------------------------------------- demo and evaluate


def test_demo_and_evaluate(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--subjects", "robot_arm", "--resolution", "40",
               "--frames", "10"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    sub = out / "robot_arm"
    assert sorted(p.name for p in sub.iterdir()) == [
        "evaluation.json", "ground_truth.npz", "result", "volumes.npz"]
    assert sorted(p.name for p in (sub / "result").iterdir()) == [
        "ellipsoids.npz", "motion.npz", "report", "run.json", "skeleton.bvh", "subject.glb"]
    line = next(ln for ln in captured.out.splitlines() if ln.startswith("robot_arm"))
    for word in ("bodies", "joints found", "key", "voxels", " m ", "segmentation F", "ms/frame"):
        assert word in line
    saved = json.loads((sub / "evaluation.json").read_text())
    assert saved["result"] == str(sub / "result" / "motion.npz")

    assert main(["evaluate", str(sub / "result"), str(sub / "ground_truth.npz")]) == 0
    text = capsys.readouterr().out
    assert "Joints" in text and "Segmentation" in text and "Bone lengths" in text
    assert main(["evaluate", str(sub / "result"), str(sub / "ground_truth.npz"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["n_found"] == saved["n_found"] and ev["f_measure"] == pytest.approx(saved["f_measure"])

    # Evaluating against the wrong ground truth is a one-line input error.
    other = tmp_path / "other"
    assert main(["demo", "--out", str(other), "--subjects", "robot_arm", "--resolution", "40",
                 "--frames", "12", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(sub / "result"), str(other / "robot_arm" / "ground_truth.npz")]) == 2
    _assert_one_line_error(capsys.readouterr().err, "frames")
    assert main(["evaluate", str(tmp_path / "nothing"), str(sub / "ground_truth.npz")]) == 2
    _assert_one_line_error(capsys.readouterr().err, "nothing")


def test_demo_json_and_refusal_to_overwrite_foreign_files(tmp_path, capsys):
    out = tmp_path / "demo"
    (out / "human").mkdir(parents=True)
    (out / "human" / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(out), "--subjects", "human", "--frames", "4",
                 "--resolution", "24"]) == 2
    _assert_one_line_error(capsys.readouterr().err, "notes.txt")
    assert (out / "human" / "notes.txt").read_text() == "mine"
    assert main(["demo", "--out", str(out), "--subjects", "robot_arm", "--frames", "6",
                 "--resolution", "32", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    (row,) = summary["subjects"]
    assert row["subject"] == "robot_arm" and row["frames"] == 6 and row["resolution"] == 32
    assert row["joints_true"] == 5 and 0 <= row["joints_found"] <= 5


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 10**6), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)),
                                                 max_size=4))
def test_damaged_npz_is_an_input_error_or_readable(tmp_path, cut, flips):
    """Property: truncating or corrupting a volume file gives an InputError, never another
    exception (which the command line would report as an internal error)."""
    from mcubed import InputError, open_volumes

    good = tmp_path / "good.npz"
    if not good.exists():
        save_volumes(good, _occupancy(), _grid())
    data = bytearray(good.read_bytes())
    data = data[: cut % (len(data) + 1)]
    for pos, value in flips:
        if data:
            data[pos % len(data)] = value
    bad = tmp_path / "damaged.npz"
    bad.write_bytes(bytes(data))
    try:
        seq = open_volumes(bad)
        for t in range(seq.n_frames):
            seq.frame(t)
    except InputError as exc:
        assert "damaged.npz" in str(exc) and "\n" not in str(exc)


def test_demo_interrupted_keeps_finished_subjects_only(tmp_path, capsys, monkeypatch):
    import mcubed.pipeline

    real_run = mcubed.pipeline.run
    calls = []

    def second_interrupted(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run(*args, **kwargs)

    monkeypatch.setattr(mcubed.pipeline, "run", second_interrupted)
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--subjects", "robot_arm,human", "--resolution", "32",
               "--frames", "6", "--quiet"])
    assert rc == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mcubed: interrupted;") and "human" in err[0]
    assert (out / "robot_arm" / "result" / "motion.npz").is_file()
    assert not (out / "human").exists()
    assert [p.name for p in out.iterdir()] == ["robot_arm"]  # no hidden partial folder


@pytest.mark.slow
@pytest.mark.parametrize("signame, code, word", [("SIGTERM", 143, "terminated"), ("SIGINT", 130, "interrupted")])
def test_a_stopped_run_leaves_no_output_and_says_so(tmp_path, signame, code, word):
    """A run stopped by a signal (Ctrl-C, or a scheduler's SIGTERM) removes what it
    was writing and prints one line."""
    import signal
    import time

    from mcubed.synth.render import render_sequence
    from mcubed.synth.subjects import human

    occ, grid, _ = render_sequence(human(n_frames=150), resolution=128)
    save_volumes(tmp_path / "long.npz", occ, grid)
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    proc = subprocess.Popen([sys.executable, "-m", "mcubed", "run", str(tmp_path / "long.npz"),
                             "--out", str(out), "-q"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    time.sleep(3.0)
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(getattr(signal, signame))
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code
    assert stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"mcubed: {word}; ") and "Traceback" not in stderr, stderr
    _no_output(out)


# The finalizer's exception is printed, as Python does, and pytest reports it.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_an_interrupt_swallowed_by_a_finalizer_still_stops_the_run(tmp_path, capsys, monkeypatch):
    """Python only prints an exception raised inside a finalizer (``__del__``),
    and a signal can land there: the run must still stop before committing
    any output, and say so."""
    import mcubed.pipeline
    from mcubed.output import interrupt
    from mcubed.synth.render import render_sequence
    from mcubed.synth.subjects import robot_arm

    occ, grid, _ = render_sequence(robot_arm(n_frames=8), resolution=32)
    save_volumes(tmp_path / "arm.npz", occ, grid)
    real_run = mcubed.pipeline.run

    class Finalized:
        def __del__(self):
            interrupt(KeyboardInterrupt)  # as the SIGINT handler does, inside a finalizer

    def run_with_a_lost_interrupt(*args, **kwargs):
        Finalized()  # its interrupt is printed and swallowed
        return real_run(*args, **kwargs)

    monkeypatch.setattr(mcubed.pipeline, "run", run_with_a_lost_interrupt)
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "arm.npz"), "--out", str(out), "-q"]) == 130
    err = capsys.readouterr().err
    assert "mcubed: interrupted; " in err
    _no_output(out)
    # Forgotten once the run has ended: the next one writes its output.
    monkeypatch.setattr(mcubed.pipeline, "run", real_run)
    assert main(["run", str(tmp_path / "arm.npz"), "--out", str(out), "-q"]) == 0
    assert (out / "motion.npz").is_file()
