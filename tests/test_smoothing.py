"""Temporal smoothing of body poses: noise out, motion and outliers handled."""

import numpy as np
from scipy.spatial.transform import Rotation

from mcubed.bodies import BodyMotion
from mcubed.smoothing import smooth_motion, whittaker_gcv


def _signal(n=120):
    t = np.arange(n)
    return np.stack([np.sin(2 * np.pi * t / 40), 0.5 * np.cos(2 * np.pi * t / 25), 0.02 * t], axis=1)


def _acc(p):
    return np.mean(np.linalg.norm(np.diff(p, 2, axis=0), axis=1))


def test_noise_is_reduced_and_the_motion_kept():
    rng = np.random.default_rng(0)
    truth = _signal()
    noisy = truth + rng.normal(0, 0.05, truth.shape)
    before = np.sqrt(np.mean((noisy - truth) ** 2))
    # Plain GCV (gamma 1) on white noise.
    smooth, lam = whittaker_gcv(noisy, gamma=1.0)
    assert lam > 0
    after = np.sqrt(np.mean((smooth - truth) ** 2))
    assert after < 0.5 * before
    # Acceleration, what jitter inflates, comes back near the truth's.
    assert _acc(smooth) < 1.5 * _acc(truth) < _acc(noisy)
    # The default weighs the degrees of freedom more: a smoother fit, a little
    # further from white-noise data.
    default, lam_default = whittaker_gcv(noisy)
    assert lam_default > lam
    assert _acc(default) <= _acc(smooth)
    assert np.sqrt(np.mean((default - truth) ** 2)) < 0.65 * before


def test_noise_correlated_over_frames_is_taken_off_by_the_default():
    # Registration errors are correlated from frame to frame (each ICP starts
    # from the last pose): plain GCV takes part of them for motion.
    from scipy.signal import lfilter

    truth = _signal()
    for seed in range(4):
        rng = np.random.default_rng(seed)
        noise = lfilter([1.0], [1.0, -0.7], rng.normal(0, 0.03, truth.shape), axis=0)
        noisy = truth + noise
        plain, _ = whittaker_gcv(noisy, gamma=1.0)
        default, _ = whittaker_gcv(noisy)
        assert _acc(default) < 1.2 * _acc(truth) < _acc(plain)
        assert np.sqrt(np.mean((default - truth) ** 2)) < 1.1 * np.sqrt(np.mean(noise**2))


def test_a_linear_trend_passes_unchanged():
    line = np.outer(np.arange(50.0), [0.3, -1.0, 2.0]) + [1.0, 2.0, 3.0]
    smooth, _ = whittaker_gcv(line)
    np.testing.assert_allclose(smooth, line, atol=1e-9)


def test_a_slipped_frame_is_bridged_not_smeared():
    rng = np.random.default_rng(1)
    truth = _signal(90)
    noisy = truth + rng.normal(0, 0.02, truth.shape)
    noisy[45] += [0.8, -0.8, 0.5]  # one registration that slipped
    robust, _ = whittaker_gcv(noisy, robust=True)
    plain, _ = whittaker_gcv(noisy, robust=False)
    err = lambda s: np.linalg.norm(s - truth, axis=1)
    assert err(robust)[43:48].max() < 0.5 * err(plain)[43:48].max()
    assert err(robust)[43:48].max() < 0.1


def test_smoothed_poses_are_rotations_and_follow_the_body():
    rng = np.random.default_rng(2)
    n, b = 80, 2
    angles = np.stack([np.linspace(0, 1.5, n), np.sin(np.linspace(0, 6, n))], axis=1)
    rot = np.stack([Rotation.from_rotvec(np.outer(angles[:, i], [0, 0, 1] if i else [1, 0, 0])).as_matrix()
                    for i in range(b)], axis=1)
    centers = np.array([[10.0, 0, 0], [0, 20.0, 5]])
    path = np.stack([np.linspace(0, 8, n)[:, None] * [1, 0, 0], np.zeros((n, 3))], axis=1) + centers
    trans = path - np.einsum("tbij,bj->tbi", rot, centers)
    noise = Rotation.from_rotvec(rng.normal(0, 0.01, (n, b, 3)).reshape(-1, 3)).as_matrix().reshape(n, b, 3, 3)
    shake = rng.normal(0, 0.1, trans.shape)
    noise[0], shake[0] = np.eye(3), 0.0  # frame 0 is the exact reference
    noisy = BodyMotion(noise @ rot, trans + shake)
    out = smooth_motion(noisy, centers)
    np.testing.assert_allclose(out.rotations @ np.swapaxes(out.rotations, -1, -2),
                               np.broadcast_to(np.eye(3), out.rotations.shape), atol=1e-9)
    assert np.all(np.linalg.det(out.rotations) > 0)
    moved = lambda m: np.einsum("tbij,bj->tbi", m.rotations, centers) + m.translations
    assert np.abs(moved(out) - path).mean() < 0.6 * np.abs(moved(noisy) - path).mean()


def test_short_sequences_are_returned_as_they_are():
    y = np.random.default_rng(3).normal(size=(4, 3))
    out, lam = whittaker_gcv(y)
    np.testing.assert_array_equal(out, y)
    assert lam == 0.0


def test_frame_zero_stays_the_reference():
    rng = np.random.default_rng(4)
    n = 30
    rot = Rotation.from_rotvec(np.c_[np.zeros(n), np.zeros(n), np.linspace(0, 1, n)]).as_matrix()[:, None]
    rot = rot @ Rotation.from_rotvec(rng.normal(0, 0.01, (n, 3))).as_matrix()[:, None]
    rot[0] = np.eye(3)
    trans = rng.normal(0, 0.2, (n, 1, 3))
    trans[0] = 0
    out = smooth_motion(BodyMotion(rot, trans), np.array([[5.0, 5.0, 5.0]]))
    np.testing.assert_allclose(out.rotations[0, 0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(out.translations[0, 0], 0.0, atol=1e-12)


def test_a_bone_spun_about_itself_keeps_its_smoothed_direction():
    # A limb swinging smoothly about z whose poses also spin about its own bone
    # (x) at random, as a round limb's registration leaves them: the child's
    # joint, carried along the bone, should follow the smooth swing.
    rng = np.random.default_rng(5)
    n = 60
    swing = Rotation.from_rotvec(np.outer(np.sin(np.linspace(0, 3, n)), [0, 0, 1])).as_matrix()
    spin = Rotation.from_rotvec(np.outer(rng.uniform(-2.5, 2.5, n), [1, 0, 0])).as_matrix()
    spin[0] = np.eye(3)
    rot = (swing @ spin)[:, None]
    joint = np.array([[0.0, 0.0, 0.0]])
    bone = np.array([[12.0, 0.0, 0.0]])
    motion = BodyMotion(rot, np.zeros((n, 1, 3)))
    truth = swing @ bone[0]
    plain = smooth_motion(motion, joint).rotations[:, 0] @ bone[0]
    carried = smooth_motion(motion, joint, bone).rotations[:, 0] @ bone[0]
    # The bone goes where its own path, smoothed, goes (within the smoother's
    # bias at the ends of the sequence); the projection of the entries' smooth
    # swings it by voxels.
    alone, _ = whittaker_gcv(rot[:, 0] @ bone[0], pin_first=True)
    np.testing.assert_allclose(carried, 12.0 * alone / np.linalg.norm(alone, axis=1, keepdims=True), atol=1e-9)
    assert np.abs(carried - truth).max() < 0.6
    assert np.abs(plain - truth).max() > 3.0
    np.testing.assert_allclose(np.linalg.norm(carried, axis=1), 12.0)
    out = smooth_motion(motion, joint, bone).rotations
    np.testing.assert_allclose(out @ np.swapaxes(out, -1, -2), np.broadcast_to(np.eye(3), out.shape), atol=1e-9)
