"""Procedural subjects: a human, a dog-like quadruped and a 6-axis robot arm.

Dimensions are in metres and every subject stands on the plane ``z = 0`` with
``+z`` up (``up = 2``). Motions are sums of sinusoids with unrelated
frequencies, so no two joints move in lockstep and every joint of the human and
the robot turns by at least 35° relative to its parent within the default 90
frames, while the fastest surface point stays below about 1.5 m/s. The ``seed``
jitters the phases of all sinusoids (by at most ±0.3 rad), so different seeds
give different but equally well-behaved sequences.

Axes of the rest pose:

* human: faces ``+y``; ``+x`` is the subject's right, so ``_l`` bodies lie at
  ``x < 0``; arms hang down, legs straight.
* quadruped: faces ``+x``; ``+y`` is its left (``fl``/``hl`` legs at ``y > 0``).
* robot arm: base at the origin, upper arm vertical, forearm along ``+y``.
"""

from __future__ import annotations

from functools import partial
from typing import Callable

import numpy as np

from .model import ArticulatedModel, Primitive, SyntheticSequence, axis_rotation

__all__ = ["MAX_SPEED", "SUBJECTS", "arm_rest_weight", "human", "quadruped", "robot_arm"]


class _Builder:
    """Collects bodies and primitives; bodies must be added parents first."""

    def __init__(self, name: str, up: int = 2):
        self.name = name
        self.up = up
        self.bodies: list[str] = []
        self.joints: list[str] = []
        self.parents: list[int] = []
        self.rest: list[np.ndarray] = []
        self.prims: list[Primitive] = []

    def body(self, name: str, joint: str, parent: str | None, joint_pos) -> int:
        self.bodies.append(name)
        self.joints.append(joint)
        self.parents.append(-1 if parent is None else self.bodies.index(parent))
        self.rest.append(np.asarray(joint_pos, dtype=float))
        return len(self.bodies) - 1

    def capsule(self, body: int, p0, p1, r0: float, r1: float | None = None) -> None:
        self.prims.append(Primitive.capsule(body, p0, p1, r0, r1))

    def ellipsoid(self, body: int, center, radii, axes=None) -> None:
        self.prims.append(Primitive.ellipsoid(body, center, radii, axes))

    def build(self) -> ArticulatedModel:
        return ArticulatedModel(
            name=self.name,
            body_names=list(self.bodies),
            joint_names=list(self.joints),
            parents=np.array(self.parents),
            rest_joints=np.array(self.rest),
            primitives=list(self.prims),
            up=self.up,
        )


class _Waves:
    """Sinusoids in degrees over the frame times, with seeded phase jitter."""

    def __init__(self, n_frames: int, fps: float, seed: int, tempo: float = 1.0):
        if n_frames < 1:
            raise ValueError(f"n_frames must be positive, got {n_frames}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.n = int(n_frames)
        # Motion time: real time scaled by the tempo (see `_paced`).
        self.t = tempo * np.arange(n_frames) / float(fps)
        self.rng = np.random.default_rng(seed)

    def angle(self, freq: float, phase: float) -> np.ndarray:
        """Jittered phase angle ``2π freq t + phase + jitter`` (radians)."""
        return 2.0 * np.pi * freq * self.t + phase + self.rng.uniform(-0.3, 0.3)

    def __call__(self, mean: float, amp: float, freq: float, phase: float) -> np.ndarray:
        """``mean + amp sin(2π freq t + phase + jitter)`` in degrees."""
        return mean + amp * np.sin(self.angle(freq, phase))


def _r(axis: int, degrees: np.ndarray) -> np.ndarray:
    return axis_rotation(axis, np.radians(degrees))


def _softmin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth minimum (keeps the ground-contact height differentiable)."""
    m = np.minimum(a, b)
    return m - k * np.log(np.exp(-(a - m) / k) + np.exp(-(b - m) / k))


def _lowest_z(model: ArticulatedModel, transforms: np.ndarray, body: int) -> np.ndarray:
    """Lowest z [T] of the primitives of ``body`` under ``transforms`` [T, B, 4, 4]."""
    lows = [p.bounds(transforms[:, body])[0][:, 2] for p in model.primitives if p.body == body]
    return np.min(lows, axis=0)


#: Speed bound of every surface point (m/s).
MAX_SPEED = 1.45


def _paced(
    model: ArticulatedModel,
    motion: Callable[[ArticulatedModel, "_Waves"], tuple[np.ndarray, np.ndarray]],
    n_frames: int,
    fps: float,
    seed: int,
) -> SyntheticSequence:
    """Evaluate a motion, slowed down uniformly if any point would exceed `MAX_SPEED`.

    Every motion is a function of (tempo × time) only, so speeds scale with the
    tempo; a few rounds settle the discrete frame sampling.
    """
    tempo = 1.0
    for _ in range(6):
        rots, trans = motion(model, _Waves(n_frames, fps, seed, tempo))
        seq = SyntheticSequence(
            model=model,
            body_transforms=model.pose(rots, trans),
            fps=float(fps),
            local_rotations=rots,
            root_translation=trans,
        )
        top = float(seq.point_speeds().max()) if n_frames > 1 else 0.0
        if top <= MAX_SPEED:
            break
        tempo *= 0.99 * MAX_SPEED / top
    return seq


# --------------------------------------------------------------------------- human
def _human_model() -> ArticulatedModel:
    b = _Builder("human", up=2)
    torso = b.body("torso", "root", None, [0.0, 0.0, 0.95])
    # Pelvis, abdomen, chest and shoulder girdle overlap into one rigid torso.
    b.ellipsoid(torso, [0.0, -0.01, 0.96], [0.165, 0.115, 0.11])
    b.ellipsoid(torso, [0.0, 0.0, 1.12], [0.14, 0.10, 0.13])
    b.ellipsoid(torso, [0.0, 0.0, 1.31], [0.175, 0.11, 0.15])
    b.capsule(torso, [-0.15, 0.0, 1.42], [0.15, 0.0, 1.42], 0.065)
    head = b.body("head", "neck", "torso", [0.0, 0.0, 1.50])
    b.capsule(head, [0.0, 0.0, 1.45], [0.0, 0.01, 1.58], 0.055, 0.05)
    b.ellipsoid(head, [0.0, 0.015, 1.655], [0.075, 0.095, 0.105])
    for side, sx in (("l", -1.0), ("r", 1.0)):
        shoulder = np.array([0.19 * sx, 0.0, 1.43])
        elbow = np.array([0.19 * sx, 0.0, 1.14])
        wrist = np.array([0.19 * sx, 0.0, 0.885])
        ua = b.body(f"upper_arm_{side}", f"shoulder_{side}", "torso", shoulder)
        b.capsule(ua, shoulder, elbow, 0.05, 0.04)
        fa = b.body(f"forearm_{side}", f"elbow_{side}", f"upper_arm_{side}", elbow)
        b.capsule(fa, elbow, wrist, 0.04, 0.03)
        # The hand is a flat ellipsoid, palm facing the thigh, rigid with the forearm.
        b.ellipsoid(fa, [0.19 * sx, 0.0, 0.80], [0.022, 0.05, 0.09])
    for side, sx in (("l", -1.0), ("r", 1.0)):
        hip = np.array([0.09 * sx, 0.0, 0.92])
        knee = np.array([0.09 * sx, 0.0, 0.50])
        ankle = np.array([0.09 * sx, 0.0, 0.08])
        th = b.body(f"thigh_{side}", f"hip_{side}", "torso", hip)
        b.capsule(th, hip, knee, 0.08, 0.055)
        sh = b.body(f"shin_{side}", f"knee_{side}", f"thigh_{side}", knee)
        b.capsule(sh, knee, ankle, 0.052, 0.035)
        ft = b.body(f"foot_{side}", f"ankle_{side}", f"shin_{side}", ankle)
        b.ellipsoid(ft, [0.09 * sx, 0.055, 0.037], [0.045, 0.125, 0.037])
    return b.build()


def human(n_frames: int = 90, fps: float = 25.0, seed: int = 0, arm_rest: bool = False) -> SyntheticSequence:
    """A 1.75 m human doing a gymnastics mix.

    Twelve bodies: torso (root; pelvis to chest as one rigid body), head,
    upper_arm_l/r, forearm_l/r (hand attached), thigh_l/r, shin_l/r, foot_l/r.
    Joints: root, neck, shoulder_*, elbow_*, hip_*, knee_*, ankle_*. The motion
    mixes jumping-jack arm and leg abduction, arm circles (abduction and
    flexion out of phase), elbow flexion, squats and kicks (hip, knee, ankle),
    torso twist and bends, head nod and turn, a sway and a slow turn about the
    vertical. Elbows and knees are hinges kept within 0–130°; the arms stay
    abducted by at least 15° so they do not sink into the torso; the feet are
    kept on the ground by the root height.

    Parameters
    ----------
    n_frames : int
    fps : float
    seed : int
        Jitters the phases of the motion.
    arm_rest : bool
        The left arm hangs against the side of the torso, touching it, for the
        middle third of the sequence (see `arm_rest_weight`): a limb whose voxels
        merge with the torso's for a while. The rest of the motion is the same
        as without, apart from a possibly slower tempo (`_paced`).

    Returns
    -------
    SyntheticSequence
    """
    motion = partial(_human_motion, arm_rest=True) if arm_rest else _human_motion
    return _paced(_human_model(), motion, n_frames, fps, seed)


#: Pose of the resting arm (degrees): no abduction, so the upper arm's capsule
#: dips into the chest and the hand into the hip, with the elbow nearly straight.
_ARM_REST = {"abd": 0.0, "flex": 4.0, "tw": 0.0, "elbow": 8.0}
#: Motion time (s) over which the arm enters and leaves the resting pose.
_ARM_REST_RAMP = 0.9


def arm_rest_weight(w: _Waves) -> np.ndarray:
    """Blend [T] from the free arm motion (0) to the resting pose (1).

    It is 1 over the middle third of the frames (``round(T/3) … round(2T/3) − 1``)
    and eases in and out (smoothstep) over `_ARM_REST_RAMP` s of motion time
    before and after, so a slower tempo (`_paced`) also slows the arm's way in
    and out (in a short sequence the ramps may be cut short by its ends).
    """
    n = w.n
    if n < 3:
        return np.zeros(n)
    scale = w.t[1] - w.t[0]  # motion time per frame
    start, end = round(n / 3.0) * scale, (round(2.0 * n / 3.0) - 1) * scale  # first and last held frame
    ramp = _ARM_REST_RAMP
    u = np.clip(np.minimum(w.t - (start - ramp), (end + ramp) - w.t) / ramp, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _human_motion(model: ArticulatedModel, w: _Waves, arm_rest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_bodies
    rots = np.broadcast_to(np.eye(3), (w.n, n, 3, 3)).copy()
    idx = {name: i for i, name in enumerate(model.body_names)}

    # Torso: slow turn plus a twist, a forward bend and a side bend.
    turn = _r(2, w(0.0, 55.0, 1.0 / 14.0, 0.0))
    bend = -(w(12.0, 12.0, 0.23, -1.2))  # negative x rotation bends the chest forward
    upper = _r(2, w(0.0, 12.0, 0.45, 0.7)) @ _r(1, w(0.0, 10.0, 0.31, 2.0)) @ _r(0, bend)
    rots[:, idx["torso"]] = turn @ upper
    # The legs are designed relative to the turning body only, as a person bends
    # and twists at the hips while the legs stay put: undo the upper-body part.
    undo = np.swapaxes(upper, -1, -2)
    rots[:, idx["head"]] = _r(2, w(0.0, 40.0, 0.29, 1.3)) @ _r(1, w(0.0, 10.0, 0.41, 0.0)) @ _r(0, w(-5.0, 20.0, 0.5, 0.4))

    # Arms: R_y abduction (sign per side), then flexion about x, then twist.
    arm = {
        "l": dict(abd=(70.0, 50.0, 0.30, -1.0), flex=(15.0, 32.0, 0.39, 0.5), tw=(0.0, 25.0, 0.35, 0.2),
                  elbow=(60.0, 45.0, 0.36, 2.2)),
        "r": dict(abd=(65.0, 50.0, 0.26, 1.9), flex=(20.0, 30.0, 0.41, 2.6), tw=(0.0, 25.0, 0.33, 1.1),
                  elbow=(55.0, 45.0, 0.33, -0.4)),
    }
    rest = arm_rest_weight(w) if arm_rest else None
    for s, sx in (("l", 1.0), ("r", -1.0)):
        p = arm[s]
        # Every wave is drawn, used or not, so the seed's phases stay the same.
        angles = {"abd": np.maximum(w(*p["abd"]), 15.0), "flex": w(*p["flex"]), "tw": w(*p["tw"]),
                  "elbow": np.clip(w(*p["elbow"]), 0.0, 130.0)}
        if rest is not None and s == "l":
            angles = {k: (1.0 - rest) * v + rest * _ARM_REST[k] for k, v in angles.items()}
        rots[:, idx[f"upper_arm_{s}"]] = _r(1, sx * angles["abd"]) @ _r(0, angles["flex"]) @ _r(2, angles["tw"])
        rots[:, idx[f"forearm_{s}"]] = _r(0, angles["elbow"])  # hinge

    # Legs: hip ball joint (abduction never crosses the midline), knee hinge, ankle.
    leg = {
        "l": dict(flex=(25.0, 35.0, 0.21, 0.9), abd=(12.0, 12.0, 0.34, 1.7), tw=(0.0, 12.0, 0.27, 0.3),
                  knee=(50.0, 40.0, 0.29, -0.8), ank=(0.0, 32.0, 0.36, 0.3), inv=(0.0, 8.0, 0.6, 0.0)),
        "r": dict(flex=(20.0, 35.0, 0.25, 3.4), abd=(12.0, 12.0, 0.29, -0.6), tw=(0.0, 12.0, 0.23, 2.1),
                  knee=(45.0, 40.0, 0.26, 1.5), ank=(0.0, 32.0, 0.33, 2.0), inv=(0.0, 8.0, 0.53, 1.0)),
    }
    for s, sx in (("l", 1.0), ("r", -1.0)):
        p = leg[s]
        abd = np.maximum(w(*p["abd"]), 0.0)
        rots[:, idx[f"thigh_{s}"]] = undo @ _r(1, sx * abd) @ _r(0, w(*p["flex"])) @ _r(2, w(*p["tw"]))
        rots[:, idx[f"shin_{s}"]] = _r(0, -np.clip(w(*p["knee"]), 0.0, 130.0))  # hinge, shin goes back
        rots[:, idx[f"foot_{s}"]] = _r(0, w(*p["ank"])) @ _r(1, sx * w(*p["inv"]))

    trans = np.zeros((w.n, 3))
    trans[:, 0] = w(0.0, 0.08, 0.19, 0.3)
    trans[:, 1] = w(0.0, 0.10, 0.13, 0.0)
    # Root height that keeps the lower foot on the floor (squats lower the body).
    m = model.pose(rots, trans)
    low = _softmin(_lowest_z(model, m, idx["foot_l"]), _lowest_z(model, m, idx["foot_r"]), 0.01)
    trans[:, 2] = -low
    return rots, trans


# --------------------------------------------------------------------------- quadruped
def _quadruped_model() -> ArticulatedModel:
    b = _Builder("quadruped", up=2)
    torso = b.body("torso", "root", None, [0.0, 0.0, 0.50])
    b.ellipsoid(torso, [0.0, 0.0, 0.50], [0.30, 0.12, 0.13])
    b.ellipsoid(torso, [0.17, 0.0, 0.49], [0.16, 0.13, 0.15])  # deep chest
    b.ellipsoid(torso, [-0.20, 0.0, 0.50], [0.13, 0.11, 0.11])  # haunches
    head = b.body("head", "neck", "torso", [0.28, 0.0, 0.56])
    b.capsule(head, [0.27, 0.0, 0.55], [0.42, 0.0, 0.70], 0.065, 0.055)
    b.ellipsoid(head, [0.46, 0.0, 0.74], [0.09, 0.07, 0.07])
    b.capsule(head, [0.52, 0.0, 0.73], [0.62, 0.0, 0.70], 0.04, 0.03)  # snout
    for sy in (-1.0, 1.0):  # ears make head roll and turn visible
        b.ellipsoid(head, [0.44, 0.045 * sy, 0.81], [0.02, 0.02, 0.035])
    tail = b.body("tail", "tail_base", "torso", [-0.31, 0.0, 0.56])
    b.capsule(tail, [-0.31, 0.0, 0.56], [-0.58, 0.0, 0.66], 0.03, 0.015)
    for leg, sy in (("fl", 1.0), ("fr", -1.0)):
        top = np.array([0.22, 0.08 * sy, 0.46])
        mid = np.array([0.22, 0.08 * sy, 0.27])
        up = b.body(f"upper_leg_{leg}", f"shoulder_{leg}", "torso", top)
        b.capsule(up, top, mid, 0.05, 0.035)
        lo = b.body(f"lower_leg_{leg}", f"elbow_{leg}", f"upper_leg_{leg}", mid)
        b.capsule(lo, mid, [0.22, 0.08 * sy, 0.05], 0.03, 0.025)
        b.ellipsoid(lo, [0.24, 0.08 * sy, 0.025], [0.04, 0.03, 0.025])  # paw
    for leg, sy in (("hl", 1.0), ("hr", -1.0)):
        top = np.array([-0.24, 0.08 * sy, 0.47])
        mid = np.array([-0.20, 0.08 * sy, 0.28])
        up = b.body(f"upper_leg_{leg}", f"hip_{leg}", "torso", top)
        b.capsule(up, top, mid, 0.06, 0.04)
        lo = b.body(f"lower_leg_{leg}", f"knee_{leg}", f"upper_leg_{leg}", mid)
        b.capsule(lo, mid, [-0.25, 0.08 * sy, 0.05], 0.032, 0.025)
        b.ellipsoid(lo, [-0.23, 0.08 * sy, 0.025], [0.04, 0.03, 0.025])  # paw
    return b.build()


def quadruped(n_frames: int = 90, fps: float = 25.0, seed: int = 0) -> SyntheticSequence:
    """A dog-like quadruped (about 1 m from nose to tail base) walking.

    Eleven bodies: torso (root), head (neck and head as one body), tail, and
    per leg an upper and a lower leg (the paw is rigid with the lower leg).
    Legs: ``fl``, ``fr`` (front left/right: joints shoulder_*, elbow_*) and
    ``hl``, ``hr`` (hind: hip_*, knee_*). A lateral-sequence walk (legs a
    quarter cycle apart, lower legs flexing during swing), head nods and turns,
    tail wags, torso pitch, roll and a slow turn, and a slow out-and-back
    forward translation (the paws slide: the grid stays compact).

    Parameters
    ----------
    n_frames : int
    fps : float
    seed : int
        Jitters the phases of the motion.

    Returns
    -------
    SyntheticSequence
    """
    return _paced(_quadruped_model(), _quadruped_motion, n_frames, fps, seed)


def _quadruped_motion(model: ArticulatedModel, w: _Waves) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_bodies
    rots = np.broadcast_to(np.eye(3), (w.n, n, 3, 3)).copy()
    idx = {name: i for i, name in enumerate(model.body_names)}
    stride = 0.7  # Hz
    rots[:, idx["torso"]] = (
        _r(2, w(0.0, 30.0, 1.0 / 10.0, 0.0) + w(0.0, 4.0, stride, 0.5))
        @ _r(1, w(0.0, 5.0, 2 * stride, 0.2))
        @ _r(0, w(0.0, 5.0, stride, 1.1))
    )
    rots[:, idx["head"]] = _r(2, w(0.0, 30.0, 0.27, 0.8)) @ _r(1, w(0.0, 18.0, 0.35, 2.0)) @ _r(0, w(0.0, 8.0, 0.3, 0.0))
    rots[:, idx["tail"]] = _r(2, w(0.0, 38.0, 0.9, 0.0)) @ _r(1, w(-5.0, 15.0, 0.33, 1.0))
    # Lateral-sequence walk: hind left, fore left, hind right, fore right.
    phase = {"hl": 0.0, "fl": 0.5 * np.pi, "hr": np.pi, "fr": 1.5 * np.pi}
    for leg, ph in phase.items():
        # A positive y rotation swings the paw backwards (stance), a negative one
        # forwards; the lower leg folds (paw backwards) most at mid-swing.
        ang = w.angle(stride, ph)
        swing = 28.0 * np.sin(ang)
        flex = 8.0 + 55.0 * (0.5 * (1.0 - np.cos(ang))) ** 2
        rots[:, idx[f"upper_leg_{leg}"]] = _r(1, swing) @ _r(0, w(0.0, 4.0, 0.4, ph))
        rots[:, idx[f"lower_leg_{leg}"]] = _r(1, flex)
    trans = np.zeros((w.n, 3))
    trans[:, 0] = 0.25 * (1.0 - np.cos(2.0 * np.pi * w.t / 7.2))
    trans[:, 1] = w(0.0, 0.04, 0.2, 0.0)
    m = model.pose(rots, trans)
    paws = [idx[f"lower_leg_{leg}"] for leg in ("fl", "fr", "hl", "hr")]
    low = np.min([_lowest_z(model, m, p) for p in paws], axis=0)
    trans[:, 2] = -low
    return rots, trans


# --------------------------------------------------------------------------- robot arm
def _robot_model() -> ArticulatedModel:
    b = _Builder("robot_arm", up=2)
    base = b.body("base", "base", None, [0.0, 0.0, 0.0])
    # An oblong floor plate: a base of revolution would let the turntable's yaw
    # pass for a yaw of the whole arm.
    b.ellipsoid(base, [0.0, 0.0, 0.04], [0.26, 0.16, 0.045])
    b.capsule(base, [0.0, 0.0, 0.12], [0.0, 0.0, 0.18], 0.11)
    # The shoulder sits off the waist axis, as on most industrial arms, so the
    # turntable's yaw shows in its shape (a symmetric turntable could spin unseen).
    ox = 0.12
    turn = b.body("turntable", "waist", "base", [0.0, 0.0, 0.22])
    b.capsule(turn, [0.0, 0.0, 0.21], [0.0, 0.0, 0.28], 0.12)
    b.ellipsoid(turn, [0.5 * ox, 0.0, 0.34], [0.17, 0.11, 0.08])  # shoulder housing
    b.capsule(turn, [ox - 0.07, 0.0, 0.42], [ox + 0.09, 0.0, 0.42], 0.075)
    upper = b.body("upper_arm", "shoulder", "turntable", [ox, 0.0, 0.42])
    b.capsule(upper, [ox, 0.0, 0.42], [ox, 0.0, 0.92], 0.07, 0.06)
    b.ellipsoid(upper, [ox, 0.0, 0.67], [0.055, 0.09, 0.24])  # flat side plates
    fore = b.body("forearm", "elbow", "upper_arm", [ox, 0.0, 0.92])
    b.capsule(fore, [ox - 0.08, 0.0, 0.92], [ox + 0.08, 0.0, 0.92], 0.07)  # elbow housing
    b.capsule(fore, [ox, -0.10, 0.92], [ox, 0.42, 0.92], 0.06, 0.045)  # with counterweight
    wrist = b.body("wrist", "wrist", "forearm", [ox, 0.42, 0.92])
    b.capsule(wrist, [ox - 0.05, 0.42, 0.92], [ox + 0.05, 0.42, 0.92], 0.045)
    b.capsule(wrist, [ox, 0.42, 0.92], [ox, 0.52, 0.92], 0.038)
    hand = b.body("hand", "flange", "wrist", [ox, 0.53, 0.92])
    b.ellipsoid(hand, [ox, 0.545, 0.92], [0.06, 0.02, 0.06])  # flange disc
    b.ellipsoid(hand, [ox, 0.58, 0.92], [0.075, 0.025, 0.03])  # gripper palm
    for sx in (-1.0, 1.0):  # two fingers make the roll visible
        b.capsule(hand, [ox + 0.05 * sx, 0.59, 0.92], [ox + 0.045 * sx, 0.68, 0.92], 0.016, 0.012)
    return b.build()


def robot_arm(n_frames: int = 90, fps: float = 25.0, seed: int = 0) -> SyntheticSequence:
    """An industrial 6-axis-style arm (reach about 1.2 m) on a fixed base.

    Six bodies: base (root, never moves), turntable (joint "waist", yaw about
    z), upper_arm ("shoulder", pitch about x), forearm ("elbow", pitch),
    wrist ("wrist", pitch), hand ("flange", roll about the forearm axis, with a
    two-finger gripper). Each axis moves sinusoidally at its own frequency by
    at least 35°.

    Parameters
    ----------
    n_frames : int
    fps : float
    seed : int
        Jitters the phases of the motion.

    Returns
    -------
    SyntheticSequence
    """
    return _paced(_robot_model(), _robot_arm_motion, n_frames, fps, seed)


def _robot_arm_motion(model: ArticulatedModel, w: _Waves) -> tuple[np.ndarray, np.ndarray]:
    n = model.n_bodies
    rots = np.broadcast_to(np.eye(3), (w.n, n, 3, 3)).copy()
    rots[:, 1] = _r(2, w(0.0, 50.0, 0.16, 0.3))
    rots[:, 2] = _r(0, w(-20.0, 25.0, 0.21, 1.0))  # negative x rotation leans towards +y
    rots[:, 3] = _r(0, w(5.0, 32.0, 0.27, 2.0))
    rots[:, 4] = _r(0, w(0.0, 40.0, 0.33, 0.5))
    rots[:, 5] = _r(1, w(0.0, 75.0, 0.19, 1.5))
    trans = np.zeros((w.n, 3))
    return rots, trans


SUBJECTS: dict[str, Callable[..., SyntheticSequence]] = {
    "human": human,
    "quadruped": quadruped,
    "robot_arm": robot_arm,
}
