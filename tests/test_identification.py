"""Step 3: rigid bodies from ellipsoid paths (mcubed.identification)."""

from __future__ import annotations

import numpy as np
import pytest
from analytic import axis_angle

from mcubed.identification import (
    IdentifyParameters,
    identify_bodies,
    rigidity_integrals,
    threshold_from_statistics,
)

T = 40


def two_link_arm(noise: float = 0.0, seed: int = 0):
    """Paths of a two-link arm: link A swings about the origin, link B about A's end.

    Returns centres [T, 8, 3] (voxels) with paths 0–3 on link A and 4–7 on link B.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(T)
    shoulder = np.array([40.0, 40.0, 40.0])
    along_a = np.array([[3.0, 0.0, 0.0], [8.0, 1.0, 0.0], [13.0, -1.0, 0.0], [18.0, 0.0, 1.0]])
    along_b = np.array([[3.0, 0.0, 0.0], [7.0, 1.0, 0.0], [11.0, 0.0, -1.0], [15.0, 0.0, 0.0]])
    elbow_in_a = np.array([20.0, 0.0, 0.0])
    centres = np.empty((T, 8, 3))
    for k in t:
        ra = axis_angle([0, 0, 1], 40 * np.sin(0.15 * k)) @ axis_angle([0, 1, 0], 15 * np.sin(0.07 * k))
        rb = ra @ axis_angle([0, 0, 1], 50 + 45 * np.sin(0.21 * k + 1.0))
        elbow = shoulder + ra @ elbow_in_a
        centres[k, :4] = shoulder + along_a @ ra.T
        centres[k, 4:] = elbow + along_b @ rb.T
    return centres + rng.normal(scale=noise, size=centres.shape)


@pytest.mark.parametrize("grouping", ["linkage", "seed"])
@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_two_link_arm_separates_into_two_bodies(grouping, noise):
    centres = two_link_arm(noise)
    ident = identify_bodies(centres, np.ones(8), IdentifyParameters(grouping=grouping))
    body = ident.body_of_path
    assert ident.n_bodies == 2
    assert len(set(body[:4])) == 1 and len(set(body[4:])) == 1 and body[0] != body[4]
    assert ident.t_sp > 0


def test_rigidity_integrals_vanish_for_rigid_pairs():
    centres = two_link_arm(0.0)
    integral = rigidity_integrals(centres)
    assert integral.shape == (8, 8)
    assert integral == pytest.approx(integral.T)
    assert np.abs(integral[:4, :4]).max() < 1e-9
    assert np.abs(integral[4:, 4:]).max() < 1e-9
    # Across the elbow the distances change by voxels.
    assert integral[:4, 4:].min() > 0.3
    # The paper's curve (between mean-subtracted paths) is zero only for pairs that
    # translate together, not for pairs that rotate together.
    paper = rigidity_integrals(centres, curve="paper")
    assert paper[0, 3] > 1.0
    shift = np.cumsum(np.ones((T, 1, 3)), axis=0)
    translating = np.array([[0.0, 0, 0], [5.0, 2, 1]])[None] + shift
    assert rigidity_integrals(translating, curve="paper")[0, 1] < 1e-9
    assert rigidity_integrals(translating)[0, 1] < 1e-9


def test_threshold_from_the_noise_of_the_paths():
    params = IdentifyParameters()
    clean = threshold_from_statistics(rigidity_integrals(two_link_arm(0.0)), params)
    assert clean == pytest.approx(params.min_threshold_voxels)  # no noise: the lower bound
    noisy_i = rigidity_integrals(two_link_arm(0.5, seed=3))
    noisy = threshold_from_statistics(noisy_i, params)
    off = noisy_i + np.diag(np.full(8, np.inf))
    assert noisy == pytest.approx(params.noise_factor * np.median(off.min(axis=1)))
    assert noisy > clean
    assert threshold_from_statistics(noisy_i, IdentifyParameters(t_sp=2.5)) == 2.5
    # A fixed T_sp bigger than every integral puts everything in one body.
    ident = identify_bodies(two_link_arm(0.0), np.ones(8), IdentifyParameters(t_sp=1e6))
    assert ident.n_bodies == 1 and ident.t_sp == 1e6


def _four_bodies():
    """Four rigid bodies of two paths each, centred at x = 0, +12, +30, −15 (voxels),
    each moving on its own. Body 0 is the heaviest."""
    t = np.arange(T)
    centres = np.empty((T, 8, 3))
    for b, (x, w) in enumerate([(0.0, 0.1), (12.0, 0.17), (30.0, 0.23), (-15.0, 0.29)]):
        offsets = np.array([[-2.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
        for k in t:
            rot = axis_angle([0.2 * b, 1.0, 0.5], 40 * np.sin(w * k + b))
            drift = 4.0 * np.array([0.3 * np.sin(w * k), np.sin(1.3 * w * k + b), np.cos(0.7 * w * k + b)])
            centres[k, 2 * b : 2 * b + 2] = np.array([x, 0.0, 0.0]) + drift + offsets @ rot.T
    weights = np.array([50, 50, 5, 5, 5, 5, 5, 5], float)
    return centres, weights


@pytest.mark.parametrize("grouping", ["linkage", "seed"])
def test_seed_strategy_order(grouping):
    """First seed nearest the centre of gravity; each next seed nearest the last found body."""
    centres, weights = _four_bodies()
    ident = identify_bodies(centres, weights, IdentifyParameters(grouping=grouping))
    assert ident.n_bodies == 4
    # Nearest the last found body (x = 12) is the one at x = 30, not the one at x = −15,
    # though that one is nearer the first body.
    assert ident.body_of_path.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    gravity = (weights[:, None] * centres[0]).sum(0) / weights.sum()
    assert ident.seeds[0] == int(np.argmin(np.linalg.norm(centres[0] - gravity, axis=1)))
    for b, s in enumerate(ident.seeds):
        assert ident.body_of_path[s] == b
    # An explicit centre of gravity changes where the search starts.
    ident = identify_bodies(centres, weights, IdentifyParameters(grouping=grouping),
                            gravity_center=centres[0, 6])
    assert ident.body_of_path[6] == 0


def test_a_joint_path_does_not_chain_two_bodies_with_linkage():
    """A path on the joint moves almost rigidly with both links; average linkage is
    outvoted by the many cross pairs and keeps the links apart."""
    centres = two_link_arm(0.05, seed=4)
    # The elbow: where link B's paths extrapolate back to (rigid with B, near A's end).
    elbow = centres[:, 4] + (centres[:, 4] - centres[:, 5]) * 0.75
    with_joint = np.concatenate([centres, elbow[:, None]], axis=1)
    ident = identify_bodies(with_joint, np.ones(9), IdentifyParameters(grouping="linkage"))
    body = ident.body_of_path
    assert body[0] != body[4]
    assert len(set(body[:4])) == 1 and len(set(body[4:8])) == 1
