"""The pipeline on real recordings from the shared data folder (skipped without it).

The folder is ``../shared/data`` beside the repository, or wherever the
environment variable ``MCUBED_SHARED_DATA`` points. Nothing is copied from it.

* The horse gallop mesh sequence (Sumner & Popović), voxelised at 96³, through
  the pipeline with the default parameters: a plausible skeleton (several
  bodies in one connected tree, finite joints inside the grid, rigid bones).
* The CMU walk (subject 131, trial 01) dressed in capsules by `bvh_model` and
  rendered at 96³: the in-place part of the take (BVH frames 240–480 at 60 fps,
  where the subject bends its knees and hips), scored against its ground truth.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from mcubed.evaluate import evaluate
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.volumes import VolumeSequence


def shared_folder() -> Path:
    """Where the shared recordings are: ``$MCUBED_SHARED_DATA`` or ``../shared/data``."""
    default = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return Path(os.environ.get("MCUBED_SHARED_DATA", default))


SHARED = shared_folder()
HORSE = SHARED / "horse_gallop_mesh_sequence.npz"
CMU = SHARED / "cmu_131_01_walk.bvh"

pytestmark = [pytest.mark.shared, pytest.mark.slow]


def _is_tree(parents: np.ndarray) -> bool:
    """One root, and every body reaches it without a cycle."""
    parents = np.asarray(parents)
    if np.count_nonzero(parents < 0) != 1:
        return False
    for b in range(len(parents)):
        seen, k = set(), b
        while parents[k] >= 0:
            if k in seen:
                return False
            seen.add(k)
            k = int(parents[k])
    return True


def _check_plausible(result, grid) -> dict:
    jp = result.joint_positions
    assert np.all(np.isfinite(jp))
    assert _is_tree(result.joint_parents)
    # Joints lie within the grid (a joint far outside the subject is not plausible).
    lo = np.asarray(grid.origin) - 0.5 * grid.voxel_size
    hi = lo + np.asarray(grid.shape) * grid.voxel_size
    assert np.all((jp >= lo) & (jp <= hi))
    lengths = [np.linalg.norm(jp[:, j] - jp[:, p], axis=-1) for j, p in enumerate(result.joint_parents)
               if p >= 0]
    for length in lengths:
        assert np.std(length) <= 0.02 * max(np.mean(length), grid.voxel_size)  # rigid bones
    return {"bodies": result.n_bodies,
            "bone_lengths_voxels": [round(float(np.mean(v)) / grid.voxel_size, 1) for v in lengths],
            "seconds": round(sum(result.timings.values()), 2)}


def test_shared_folder_location_is_overridable(monkeypatch, tmp_path):
    monkeypatch.setenv("MCUBED_SHARED_DATA", str(tmp_path))
    assert shared_folder() == tmp_path
    monkeypatch.delenv("MCUBED_SHARED_DATA")
    assert shared_folder().parts[-2:] == ("shared", "data")


def test_skips_cleanly_without_the_shared_folder(tmp_path):
    """With the location pointed at an empty folder, the data tests skip (not fail)."""
    import subprocess
    import sys

    env = dict(os.environ, MCUBED_SHARED_DATA=str(tmp_path))
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", __file__, "-rs", "-p", "no:cacheprovider",
         "-k", "horse or cmu"], capture_output=True, text=True, env=env, timeout=300,
        cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("SKIPPED") == 5 and "FAILED" not in proc.stdout, proc.stdout


@pytest.fixture(scope="module")
def horse96():
    if not HORSE.is_file():
        pytest.skip(f"needs {HORSE} (set MCUBED_SHARED_DATA)")
    from mcubed.mesh_files import load_mesh_sequence, mesh_sequence_volumes

    mesh = load_mesh_sequence(HORSE)
    occupancy, grid = mesh_sequence_volumes(mesh.vertices, mesh.faces, resolution=96, fps=mesh.fps, up=1)
    result = run(VolumeSequence.from_array(occupancy, grid, source=HORSE), Parameters())
    return mesh, occupancy, grid, result


def test_horse_gallop_gives_a_plausible_skeleton(horse96):
    _, _, grid, result = horse96
    figures = _check_plausible(result, grid)
    print(f"\nhorse gallop 96³, {result.n_frames} frames: {figures}, bodies {result.body_names}, "
          f"parents {result.joint_parents.tolist()}")
    assert result.n_bodies >= 5  # a torso and at least four legs' worth of parts
    # Legs hang from the torso: the root has several children.
    assert np.count_nonzero(result.joint_parents == 0) >= 3


def test_horse_gallop_96_bodies_move_the_mesh_better_than_one_rigid_motion(horse96):
    """At 96³ both hind legs' upper parts come out in one body on some machines,
    whose registration is lost: tracked as a lost body, it moves the mesh to
    61.7 per mille (117.9 before, on the machine of stops 24-25)."""
    from mcubed.mesh_scores import mesh_reconstruction

    mesh, occupancy, grid, result = horse96
    rec = mesh_reconstruction(mesh.vertices, result.body_transforms, np.argwhere(occupancy[0]),
                              result.voxel_labels[: result.voxel_label_offsets[1]], grid)
    print(f"\nhorse gallop 96³: mesh error {rec.bodies:.1f} per mille ({rec.n_bodies} bodies), "
          f"one rigid motion {rec.rigid:.1f}")
    assert rec.bodies < rec.rigid


@pytest.mark.skipif(not HORSE.is_file(), reason=f"needs {HORSE} (set MCUBED_SHARED_DATA)")
def test_horse_gallop_legs_tracked_on_their_own_surface():
    """At 128³ the galloping legs, tracked down the skeleton on the surface the
    other bodies leave, from joints solved again without the anchor and, when
    lost, from the poses they held before (`mcubed.tracking`), move the mesh to
    27.2 per mille against one rigid motion's 80.7 (29.0 on the machine of
    stop 23 without the remembered poses, 31.6 from the first joints, 60.4 when
    the legs were fitted to the whole surface)."""
    from mcubed.mesh_scores import mesh_reconstruction
    from mcubed.mesh_files import load_mesh_sequence, mesh_sequence_volumes

    mesh = load_mesh_sequence(HORSE)
    occupancy, grid = mesh_sequence_volumes(mesh.vertices, mesh.faces, resolution=128, fps=mesh.fps, up=1)
    result = run(VolumeSequence.from_array(occupancy, grid, source=HORSE), Parameters())
    rec = mesh_reconstruction(mesh.vertices, result.body_transforms, np.argwhere(occupancy[0]),
                              result.voxel_labels[: result.voxel_label_offsets[1]], grid)
    print(f"\nhorse gallop 128³: mesh error {rec.bodies:.1f} per mille ({rec.n_bodies} bodies), "
          f"one rigid motion {rec.rigid:.1f}")
    assert rec.n_bodies >= 7
    assert rec.bodies < 0.38 * rec.rigid  # 30.7: the first joints' 31.6 would fail


@pytest.fixture(scope="module")
def cmu():
    if not CMU.is_file():
        pytest.skip(f"needs {CMU} (set MCUBED_SHARED_DATA)")
    from mcubed.bvh import BvhMotion, read_bvh
    from mcubed.synth.bvh_body import bvh_model
    from mcubed.synth.render import render_sequence

    take = read_bvh(CMU)
    part = BvhMotion(take.skeleton, take.frame_time, take.values[240:480])
    seq = bvh_model(part, frame_step=2)
    occupancy, grid, gt = render_sequence(seq, resolution=96)
    result = run(VolumeSequence.from_array(occupancy, grid, source=CMU), Parameters())
    ev = evaluate(motion_arrays(result), gt)
    legs = {j.gt_name: j for j in ev.joints if j.gt_name in ("LeftHip", "RightHip", "LeftKnee", "RightKnee")}
    print(f"\nCMU 131_01 frames 240-480 at 60 fps, 96³: bodies {result.n_bodies}; joints "
          f"{ev.n_found}/{ev.n_gt_joints}, key {ev.n_key_found}/{ev.n_key_joints}, mean error "
          f"{ev.mean_error_voxels} voxels ({ev.mean_error_world} m), F {ev.f_measure}; hips/knees "
          + ", ".join(f"{n} {'found' if j.found else 'missed'} ({j.error_voxels})" for n, j in legs.items()))
    return result, grid, ev, legs


def test_cmu_walk_gives_a_skeleton_with_hips_and_knees(cmu):
    result, grid, ev, legs = cmu
    figures = _check_plausible(result, grid)
    print(f"CMU skeleton: {figures}")
    assert len(legs) == 4
    assert result.n_bodies >= 6
    assert sum(j.found for j in legs.values()) >= 2
    assert ev.mean_error_voxels is not None and ev.mean_error_voxels <= 3.0


def test_cmu_walk_all_hips_and_knees_found(cmu):
    _, _, _, legs = cmu
    assert all(j.found for j in legs.values()), {n: j.error_voxels for n, j in legs.items()}
