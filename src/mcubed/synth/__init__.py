"""Synthetic studio: articulated subjects, their voxel volumes and ground truth.

`subjects` builds procedural humans, quadrupeds and robot arms from capsules,
round cones and ellipsoids; `voxelize` turns posed models into solid occupancy
grids (triangle meshes: `mcubed.voxelize`); `render` writes a sequence as the
pipeline's input (``volumes.npz``) plus its ground truth (``ground_truth.npz``);
`bvh_body` dresses a BVH motion in capsules. Animated meshes are read by
`mcubed.mesh_files`.
"""

from .model import ArticulatedModel, Primitive, SyntheticSequence
from .render import render_sequence, write_sequence
from .subjects import SUBJECTS, human, quadruped, robot_arm
from .voxelize import fit_grid, voxelize_mesh, voxelize_model

__all__ = [
    "SUBJECTS",
    "ArticulatedModel",
    "Primitive",
    "SyntheticSequence",
    "fit_grid",
    "human",
    "quadruped",
    "render_sequence",
    "robot_arm",
    "voxelize_mesh",
    "voxelize_model",
    "write_sequence",
]
