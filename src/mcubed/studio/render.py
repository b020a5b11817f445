"""The synthetic studio: multi-camera colour images with exact ground truth.

`render_studio` writes a studio data set (see the README, "Studio data set"):

``cameras.json``
    The calibration (`mcubed.studio.cameras`).
``images/<cam>/<frame:06d>.png``
    Colour images: a textured, Lambert-shaded subject in a textured studio
    (checkered floor, striped light grey cylindrical wall), with seeded Gaussian sensor noise.
``masks/<cam>/<frame:06d>.png``
    Exact silhouettes (255 = subject), from the same rasterisation.
``background/<cam>.png``
    The empty studio, same noise model, another seed.
``ground_truth.npz``
    `mcubed.groundtruth` format on a voxel grid: joints, body transforms and
    the body label of every occupied voxel.
``solid/<frame:06d>.npy`` + ``solid/grid.json``
    The exact solid volume of every frame (voxel centres inside the subject), a
    volume folder that ``mcubed run`` reads.

The subject's texture is a per-body base colour modulated by a smooth 3-D
pattern of its material coordinates (rest-pose positions), so a surface point
has the same colour in every view and colour consistency is informative.
Shading is Lambertian from one fixed light, hence view independent too.
Frames are rendered one at a time, so memory does not grow with the sequence.
"""

from __future__ import annotations

import colorsys
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import imageio.v3 as iio
import numpy as np

from ..groundtruth import GroundTruth
from ..mesh_files import MeshSequence
from ..output import atomic_directory, atomic_file
from ..progress import progress
from ..synth.model import SyntheticSequence
from ..synth.voxelize import voxelize_model
from ..voxelize import fit_grid_voxel_size, mesh_topology, voxelize_mesh
from .cameras import Camera, look_at, ring_cameras, write_cameras_json
from .meshes import model_mesh, pose_mesh, vertex_normals
from .raster import rasterize

__all__ = ["StudioRenderer", "StudioSubject", "StudioSummary", "mesh_subject", "model_subject", "render_studio", "render_view",
           "studio_cameras"]

#: Default voxel size of the ground truth: the subject's frame-0 extent over this.
VOXELS_PER_EXTENT = 96
#: Sensor noise standard deviation, as a fraction of the full intensity range.
NOISE_STD = 0.01
#: Ambient share of the Lambert shading.
_AMBIENT = 0.35


@dataclass
class StudioSubject:
    """What the studio renders, frame by frame.

    Attributes
    ----------
    name : str
    n_frames : int
    fps : float
    up : int
        World up axis.
    faces : ndarray [F, 3]
    material : ndarray [V, 3]
        Material coordinates of the vertices (texture space).
    body : ndarray [V] int
        Body of each vertex, -1 where the subject has no bodies.
    bounds : tuple of ndarray [3]
        World bounds of the whole motion.
    extent : float
        Largest extent of the subject in its first frame.
    frame : callable
        ``frame(t) -> (vertices [V, 3], normals [V, 3])`` in world coordinates.
    solid : callable
        ``solid(t, grid) -> (occupancy [X, Y, Z] bool, labels [X, Y, Z] int)``.
    ground_truth : callable
        ``ground_truth(grid, labels, offsets) -> GroundTruth``.
    """

    name: str
    n_frames: int
    fps: float
    up: int
    faces: np.ndarray
    material: np.ndarray
    body: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray]
    extent: float
    frame: Callable = field(repr=False)
    solid: Callable = field(repr=False)
    ground_truth: Callable = field(repr=False)


def model_subject(seq: SyntheticSequence) -> StudioSubject:
    """An articulated sequence (procedural subject or BVH body) as a studio subject."""
    model = seq.model
    mesh = model_mesh(model)
    m = seq.body_transforms
    lo0, hi0 = model.swept_bounds(m[:1])

    def frame(t):
        return pose_mesh(mesh, m[t])

    def solid(t, grid):
        return voxelize_model(model, m[t], grid)

    def ground_truth(grid, labels, offsets):
        return GroundTruth(
            subject=model.name, joint_names=list(model.joint_names),
            joint_parents=model.parents.copy(), joint_positions=seq.joint_positions,
            body_names=list(model.body_names), body_transforms=np.array(m, dtype=float),
            voxel_labels=labels, voxel_label_offsets=offsets,
            origin=np.asarray(grid.origin, dtype=float), voxel_size=grid.voxel_size,
            grid_shape=grid.shape, fps=seq.fps, up=model.up)

    return StudioSubject(model.name, seq.n_frames, seq.fps, model.up, mesh.faces, mesh.vertices,
                         mesh.body, model.swept_bounds(m), float(np.max(hi0 - lo0)),
                         frame, solid, ground_truth)


def mesh_subject(seq: MeshSequence, up: int, name: str = "mesh") -> StudioSubject:
    """An animated mesh as a studio subject: no bodies, ground truth is its solid."""
    v, f = seq.vertices, seq.faces
    watertight, oriented = mesh_topology(f)
    axes = (0,) if watertight else (0, 1, 2)
    rule = "winding" if oriented else "parity"

    def frame(t):
        return v[t], vertex_normals(v[t], f)

    def solid(t, grid):
        occ = voxelize_mesh(v[t], f, grid, axes=axes, rule=rule)
        return occ, np.full(grid.shape, -1, dtype=np.int16)

    def ground_truth(grid, labels, offsets):
        n_t = v.shape[0]
        return GroundTruth(
            subject=name, joint_names=[], joint_parents=np.zeros(0, np.int64),
            joint_positions=np.zeros((n_t, 0, 3)), body_names=[],
            body_transforms=np.zeros((n_t, 0, 4, 4)), voxel_labels=labels,
            voxel_label_offsets=offsets, origin=np.asarray(grid.origin, dtype=float),
            voxel_size=grid.voxel_size, grid_shape=grid.shape, fps=seq.fps, up=up)

    bounds = (v.min(axis=(0, 1)), v.max(axis=(0, 1)))
    return StudioSubject(name, v.shape[0], seq.fps, int(up), f, v[0], np.full(v.shape[1], -1),
                         bounds, float(np.ptp(v[0], axis=0).max()), frame, solid, ground_truth)


# --------------------------------------------------------------------------- cameras
def studio_cameras(subject: StudioSubject, n: int = 8, width: int = 640, height: int = 480,
                   fov_deg: float = 50.0) -> list[Camera]:
    """A ring of ``n`` cameras around the subject's motion, all of it in view.

    The cameras look at the centre of the motion's bounds from alternating
    elevations (about 20° and 8°, so that the views are not coplanar), at the
    distance where the bounds' enclosing sphere fills the narrower field of
    view; the distance then grows until every corner of the bounds projects
    inside every image with a 5 % border.
    """
    lo, hi = subject.bounds
    target = 0.5 * (lo + hi)
    rho = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    half_h = math.radians(fov_deg) / 2.0
    half_v = math.atan(math.tan(half_h) * height / width)
    dist = rho / math.sin(min(half_h, half_v))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for _ in range(50):
        cams = ring_cameras(n, target, dist * math.cos(math.radians(14.0)), up=subject.up,
                            width=width, image_height=height, fov_deg=fov_deg,
                            tilt_heights=(dist * math.sin(math.radians(20.0)),
                                          dist * math.sin(math.radians(8.0))))
        ok = True
        for c in cams:
            uv, z = c.project(corners)
            ok &= bool(np.all(z > 0) and np.all(uv >= -0.5 + 0.05 * np.array([width, height]))
                       and np.all(uv <= np.array([width, height]) * 0.95 - 0.5))
        if ok:
            break
        dist *= 1.1
    return cams


# --------------------------------------------------------------------------- appearance
def _axes(up: int) -> tuple[int, int]:
    a, b = [i for i in range(3) if i != up]
    return a, b


def _light(up: int) -> np.ndarray:
    a, b = _axes(up)
    light = np.zeros(3)
    light[up], light[a], light[b] = 1.0, 0.45, 0.25
    return light / np.linalg.norm(light)


def body_colours(n_bodies: int) -> np.ndarray:
    """Distinct base colours [n + 1, 3]: one per body, the last for "no body"."""
    hues = (np.arange(n_bodies) * 0.618034) % 1.0
    cols = [colorsys.hsv_to_rgb(h, 0.55, 0.85) for h in hues] + [(0.80, 0.62, 0.45)]
    return np.array(cols)


def subject_albedo(material: np.ndarray, body: np.ndarray, scale: float, n_bodies: int) -> np.ndarray:
    """Texture of the subject: base colour × a smooth 3-D pattern of the material
    coordinates with a period of a fifth of the subject's extent (finer patterns
    alias at studio resolutions and blur colour consistency)."""
    k = 2.0 * np.pi / (0.2 * scale)
    p = material * k
    pattern = np.sin(p[..., 0]) * np.sin(p[..., 1] + 0.7) * np.sin(p[..., 2] + 1.3)
    fine = np.sin(2.3 * p[..., 0] + 1.7 * p[..., 1] - 1.9 * p[..., 2])
    mod = 0.68 + 0.24 * np.tanh(3.0 * pattern) + 0.08 * fine
    base = body_colours(n_bodies)[np.where(body >= 0, body, n_bodies)]
    return base * mod[..., None]


def _shade(albedo: np.ndarray, normals: np.ndarray, up: int) -> np.ndarray:
    n = normals / np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-12)
    lambert = np.clip(n @ _light(up), 0.0, None)
    return albedo * (_AMBIENT + (1.0 - _AMBIENT) * lambert)[..., None]


@dataclass
class _Studio:
    """The static studio: a floor square and a cylindrical wall, as meshes."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    kind: np.ndarray  # per vertex: 0 floor, 1 wall
    up: int
    scale: float
    centre: np.ndarray


def _studio(subject: StudioSubject, cameras: list[Camera]) -> _Studio:
    lo, hi = subject.bounds
    up = subject.up
    a, b = _axes(up)
    centre = 0.5 * (lo + hi)
    reach = max(float(np.linalg.norm((c.center - centre)[[a, b]])) for c in cameras)
    radius = 1.5 * max(reach, float(np.max(hi - lo)))
    floor_h = float(lo[up])
    top = float(max(c.center[up] for c in cameras)) + radius
    # Floor: a tessellated square (small triangles also suit distorted lenses).
    n = 48
    s = np.linspace(-radius, radius, n + 1)
    ga, gb = np.meshgrid(s, s, indexing="ij")
    fv = np.zeros(((n + 1) ** 2, 3))
    fv[:, a] = centre[a] + ga.ravel()
    fv[:, b] = centre[b] + gb.ravel()
    fv[:, up] = floor_h
    fn = np.zeros_like(fv)
    fn[:, up] = 1.0
    # Wall: a cylinder around the ring, normals pointing inwards.
    m_seg, m_row = 128, 24
    ang = np.linspace(0.0, 2.0 * np.pi, m_seg, endpoint=False)
    hs = np.linspace(floor_h, top, m_row + 1)
    gang, gh = np.meshgrid(ang, hs, indexing="ij")
    wv = np.zeros((m_seg * (m_row + 1), 3))
    wv[:, a] = centre[a] + radius * np.cos(gang.ravel())
    wv[:, b] = centre[b] + radius * np.sin(gang.ravel())
    wv[:, up] = gh.ravel()
    wn = np.zeros_like(wv)
    wn[:, a] = -np.cos(gang.ravel())
    wn[:, b] = -np.sin(gang.ravel())

    def quads(rows, cols, wrap):
        i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
        i, j = i.ravel(), j.ravel()
        i1 = (i + 1) % (rows if wrap else rows + 1)
        v00, v10 = i * (cols + 1) + j, i1 * (cols + 1) + j
        v01, v11 = v00 + 1, v10 + 1
        return np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])

    ff = quads(n, n, False)
    wf = quads(m_seg, m_row, True) + len(fv)
    verts = np.concatenate([fv, wv])
    kind = np.concatenate([np.zeros(len(fv), np.int64), np.ones(len(wv), np.int64)])
    return _Studio(verts, np.concatenate([ff, wf]), np.concatenate([fn, wn]), kind, up,
                   subject.extent, centre)


def _studio_albedo(st: _Studio, points: np.ndarray, kind: np.ndarray) -> np.ndarray:
    """Checkered floor (period a third of the subject's extent), striped wall.

    The wall is a light neutral grey, as a studio's backdrop is: a coloured one
    gave one of the subject's bodies its hue (the human's head, dark blue on a
    blue-grey wall), which background subtraction cannot tell from the wall's
    shadow, and a dark one left shaded parts of the subject within the noise of
    the wall's colour. Either way parts went missing from the silhouettes, and
    from every visual hull carved from them.
    """
    a, b = _axes(st.up)
    period = st.scale / 3.0
    rel = points - st.centre
    checker = (np.floor(rel[:, a] / period) + np.floor(rel[:, b] / period)) % 2
    floor = np.where(checker[:, None] > 0, [0.55, 0.55, 0.50], [0.30, 0.32, 0.34])
    ang = np.arctan2(rel[:, b], rel[:, a])
    stripe = 0.5 + 0.5 * np.sin(48.0 * ang)
    band = 0.5 + 0.5 * np.sin(2.0 * np.pi * points[:, st.up] / (0.5 * st.scale))
    wall = np.full(3, 0.75) * (0.7 + 0.2 * stripe + 0.1 * band)[:, None]
    return np.where((kind == 0)[:, None], floor, wall)


#: Colour of pixels that see neither subject nor studio (nothing does, normally).
_VOID = np.array([0.1, 0.1, 0.1])


def _render_background(cam: Camera, st: _Studio) -> tuple[np.ndarray, np.ndarray]:
    r = rasterize(cam, st.vertices, st.faces)
    m = r.mask
    col = np.broadcast_to(_VOID, r.depth.shape + (3,)).copy()
    pts = r.interpolate(st.faces, st.vertices)[m]
    nrm = r.interpolate(st.faces, st.normals)[m]
    kind = st.kind[st.faces[r.triangle[m], 0]]
    col[m] = _shade(_studio_albedo(st, pts, kind), nrm, st.up)
    return col.astype(np.float32), r.depth.astype(np.float32)


def _floor_pixels(cam: Camera, st: _Studio) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices of the pixels that see the floor, and the floor points they see."""
    r = rasterize(cam, st.vertices, st.faces)
    m = r.mask.copy()
    m[m] = st.kind[st.faces[r.triangle[m], 0]] == 0
    return np.flatnonzero(m), r.interpolate(st.faces, st.vertices)[m]


#: Soft-shadow blur (std) as a fraction of the subject's extent.
_SHADOW_BLUR = 0.03


def _shadow(subject: StudioSubject, vertices: np.ndarray, points: list[np.ndarray]) -> list[np.ndarray]:
    """Soft shadow of the subject on floor points: 0 (lit) to 1 (fully shaded).

    The subject is rasterised from far along the light direction (nearly
    parallel projection) and its coverage blurred by a Gaussian of 3 % of its
    extent; the floor lies below the subject, so coverage is shadow.
    """
    from scipy import ndimage

    lo, hi = subject.bounds
    target = 0.5 * (lo + hi)
    rho = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    up_vec = np.eye(3)[subject.up]
    light = _light(subject.up)
    dist = 20.0 * rho
    centre = target + dist * light
    size = 256
    f = 0.5 * size * dist / (2.0 * rho)  # ±2ρ across the image
    K = np.array([[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]])
    R = look_at(centre, target, up_vec)
    cam = Camera("light", K, np.zeros(5), R, -R @ centre, size, size)
    cover = rasterize(cam, vertices, subject.faces).mask.astype(np.float64)
    soft = ndimage.gaussian_filter(cover, _SHADOW_BLUR * subject.extent * f / dist)
    out = []
    for pts in points:
        uv, _ = cam.project(pts)
        ij = np.round(uv).astype(np.int64)
        inside = np.all((ij >= 0) & (ij < size), axis=1)
        s = np.zeros(len(pts))
        s[inside] = soft[ij[inside, 1], ij[inside, 0]]
        out.append(s)
    return out


def _noisy(image: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    noisy = image + rng.normal(0.0, std, image.shape)
    return np.round(np.clip(noisy, 0.0, 1.0) * 255.0).astype(np.uint8)


def render_view(cam: Camera, subject: StudioSubject, vertices: np.ndarray, normals: np.ndarray,
                background: np.ndarray, background_depth: np.ndarray,
                n_bodies: int) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free colour image [H, W, 3] float and silhouette [H, W] bool of one view."""
    r = rasterize(cam, vertices, subject.faces)
    mask = r.mask & (r.depth < background_depth)
    col = background.astype(np.float64)
    if mask.any():
        tri = subject.faces[r.triangle[mask]]
        w = r.barycentric[mask][..., None]
        mat = np.sum(subject.material[tri] * w, axis=1)
        nrm = np.sum(normals[tri] * w, axis=1)
        body = subject.body[tri[:, 0]]
        col[mask] = _shade(subject_albedo(mat, body, subject.extent, n_bodies), nrm, subject.up)
    return col, mask


# --------------------------------------------------------------------------- frames
class StudioRenderer:
    """A subject in the studio seen by calibrated cameras, frame by frame.

    The static studio (floor, wall) is rendered once per camera on creation;
    `frame` then renders the subject over it. Noise is drawn from generators
    seeded by (``seed``, image kind, frame, camera), so any frame can be
    rendered alone and is identical to the same frame of a whole sequence.

    Parameters
    ----------
    subject : StudioSubject
    cameras : list of Camera
    seed : int
        Seeds the sensor noise.
    noise : float
        Sensor noise standard deviation as a fraction of the intensity range.
    shadow : bool
        Cast the subject's soft shadow on the floor (the direct light blocked,
        the ambient kept); the background images stay empty and unshadowed.
    """

    def __init__(self, subject: StudioSubject, cameras: list[Camera], seed: int = 0,
                 noise: float = NOISE_STD, shadow: bool = False):
        self.subject = subject
        self.cameras = list(cameras)
        self.seed = int(seed)
        self.noise = float(noise)
        self.shadow = bool(shadow)
        self._n_bodies = int(subject.body.max()) + 1
        st = _studio(subject, self.cameras)
        self._backgrounds = [_render_background(cam, st) for cam in self.cameras]
        self._floors = [_floor_pixels(cam, st) for cam in self.cameras] if shadow else []
        # Shadowed floor keeps the ambient share of its light.
        lit = _light(subject.up)[subject.up]
        self._direct = (1.0 - _AMBIENT) * lit / (_AMBIENT + (1.0 - _AMBIENT) * lit)

    def backgrounds(self) -> list[np.ndarray]:
        """The empty studio seen by each camera, with noise [H, W, 3] uint8."""
        return [_noisy(bg, np.random.default_rng((self.seed, 2, i)), self.noise)
                for i, (bg, _) in enumerate(self._backgrounds)]

    def frame(self, t: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Colour images [H, W, 3] uint8 and exact silhouettes [H, W] bool of frame ``t``."""
        verts, normals = self.subject.frame(t)
        shades = _shadow(self.subject, verts, [p for _, p in self._floors]) if self.shadow else []
        images, masks = [], []
        for i, cam in enumerate(self.cameras):
            bg, bg_depth = self._backgrounds[i]
            if self.shadow:
                bg = bg.copy()
                flat = bg.reshape(-1, 3)
                flat[self._floors[i][0]] *= (1.0 - self._direct * shades[i])[:, None].astype(np.float32)
            col, mask = render_view(cam, self.subject, verts, normals, bg, bg_depth, self._n_bodies)
            images.append(_noisy(col, np.random.default_rng((self.seed, 1, t, i)), self.noise))
            masks.append(mask)
        return images, masks


# --------------------------------------------------------------------------- writing
@dataclass
class StudioSummary:
    """What `render_studio` wrote."""

    path: Path
    cameras: int
    frames: int
    width: int
    height: int
    grid_shape: tuple[int, int, int]
    voxel_size: float
    seconds_per_frame: float = 0.0


def render_studio(
    subject: StudioSubject, out_dir: str | Path, cameras: list[Camera] | None = None,
    n_cameras: int = 8, size: tuple[int, int] = (640, 480), voxel_size: float | None = None,
    seed: int = 0, noise: float = NOISE_STD, shadow: bool = False, show_progress: bool = False,
) -> StudioSummary:
    """Render a studio data set of a moving subject (layout: module docstring).

    Parameters
    ----------
    subject : StudioSubject
        From `model_subject` or `mesh_subject`.
    out_dir : str or Path
        Output folder, written atomically (replaced as a whole).
    cameras : list of Camera, optional
        A calibration to use; default `studio_cameras` (``n_cameras`` in a ring).
    n_cameras : int
    size : (width, height)
        Image size of the default ring.
    voxel_size : float, optional
        Ground-truth voxel size; default the subject's frame-0 extent / 96.
    seed : int
        Seeds the sensor noise.
    noise : float
        Sensor noise standard deviation as a fraction of the intensity range.
    shadow : bool
        Cast the subject's soft shadow on the floor (`StudioRenderer`).
    show_progress : bool

    Returns
    -------
    StudioSummary
    """
    start = time.perf_counter()
    if cameras is None:
        cameras = studio_cameras(subject, n_cameras, size[0], size[1])
    if voxel_size is None:
        voxel_size = subject.extent / VOXELS_PER_EXTENT
    lo, hi = subject.bounds
    grid = fit_grid_voxel_size(lo, hi, voxel_size, margin=0.05, fps=subject.fps, up=subject.up)
    renderer = StudioRenderer(subject, cameras, seed=seed, noise=noise, shadow=shadow)
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        write_cameras_json(tmp / "cameras.json", cameras, subject.up)
        (tmp / "background").mkdir()
        for cam, bg in zip(cameras, renderer.backgrounds()):
            iio.imwrite(tmp / "background" / f"{cam.name}.png", bg)
            (tmp / "images" / cam.name).mkdir(parents=True)
            (tmp / "masks" / cam.name).mkdir(parents=True)
        (tmp / "solid").mkdir()
        labels, offsets = [], [0]
        for t in progress(range(subject.n_frames), "synth", show_progress):
            images, masks = renderer.frame(t)
            for cam, img, mask in zip(cameras, images, masks):
                iio.imwrite(tmp / "images" / cam.name / f"{t:06d}.png", img)
                iio.imwrite(tmp / "masks" / cam.name / f"{t:06d}.png", mask.astype(np.uint8) * 255)
            occ, lab = subject.solid(t, grid)
            np.save(tmp / "solid" / f"{t:06d}.npy", occ)
            labels.append(lab[occ].astype(np.int32))
            offsets.append(offsets[-1] + labels[-1].size)
        with atomic_file(tmp / "solid" / "grid.json") as f:
            f.write_text(json.dumps(grid.metadata(), indent=2) + "\n")
        gt = subject.ground_truth(grid, np.concatenate(labels) if labels else np.zeros(0, np.int32),
                                  np.asarray(offsets, dtype=np.int64))
        gt.save(tmp / "ground_truth.npz")
    seconds = time.perf_counter() - start
    return StudioSummary(out_dir, len(cameras), subject.n_frames, int(cameras[0].width),
                         int(cameras[0].height), grid.shape, grid.voxel_size,
                         seconds / max(subject.n_frames, 1))
