"""Terrain generator, height look-ups and reward terms on hand-built inputs (no physics)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from piploco import terrain as T
from piploco.config import RewardScales
from piploco.go1.constants import NOMINAL_Q
from piploco.rewards import BARRIER_A, StepQuantities, barrier_phi, compute_rewards


def test_stairs_step_height_and_width():
    hs, n = 0.05, 160
    for d in (0.0, 0.5, 0.9):
        h = T.tile_heights("stairs_down", d, n, hs, np.random.default_rng(0))
        row = h[n // 2, : n // 2]  # edge -> centre
        steps = np.diff(row)[np.abs(np.diff(row)) > 1e-6]
        np.testing.assert_allclose(steps, 0.05 + 0.18 * d, rtol=1e-5)
        widths = np.diff(np.flatnonzero(np.abs(np.diff(row)) > 1e-6)) * hs
        np.testing.assert_allclose(widths, T.STAIR_WIDTH, atol=hs + 1e-6)
        up = T.tile_heights("stairs_up", d, n, hs, np.random.default_rng(0))
        np.testing.assert_allclose(up, -h)


def test_slope_and_platform():
    hs, n = 0.1, 80
    h = T.tile_heights("smooth_slope", 0.5, n, hs, np.random.default_rng(0))
    row = h[n // 2]
    np.testing.assert_allclose(np.diff(row[:20]) / hs, 0.2, rtol=1e-5)  # slope 0.4 d
    c, p = n // 2, int(T.PLATFORM_SIZE / hs / 2) - 1
    assert np.ptp(h[c - p : c + p, c - p : c + p]) < 1e-6  # flat platform
    rough = T.tile_heights("rough_slope", 1.0, n, hs, np.random.default_rng(0)) - h * 2
    assert np.abs(rough).max() <= 0.08 + 1e-6


def test_layout_difficulty_rows_and_type_columns():
    heights, origins, types = T.generate(4, 10, 8.0, 0.1, 2.0, T.HIMLOCO_PROPORTIONS, 0)
    assert heights.shape == (10 * 80 + 41, 4 * 80 + 41) and origins.shape == (4, 10, 3)
    assert np.bincount(types, minlength=5).tolist() == [1, 2, 3, 3, 1]
    # a tile's origin is the centre of its cell, and its z the platform height
    np.testing.assert_allclose(origins[2, 3, :2], (2.0 + 2.5 * 8.0, 2.0 + 3.5 * 8.0))
    terrain = T.Terrain(jnp.asarray(heights), jnp.asarray(origins), jnp.asarray(types), 0.1, False)
    np.testing.assert_allclose(T.height_at(terrain, jnp.asarray(origins[:, :, :2])), origins[:, :, 2], atol=1e-5)
    # harder rows are rougher
    stairs_col = int(np.flatnonzero(types == 3)[0])
    spans = [
        np.ptp(heights[20 + stairs_col * 80 : 20 + (stairs_col + 1) * 80, 20 + r * 80 : 20 + (r + 1) * 80])
        for r in range(4)
    ]
    assert spans == sorted(spans)


def test_height_scan_on_a_known_plane():
    hs = 0.1
    ny, nx = 60, 80
    xs = np.arange(nx) * hs
    heights = np.tile(0.3 * xs, (ny, 1)).astype(np.float32)  # z = 0.3 x
    terrain = T.Terrain(jnp.asarray(heights), jnp.zeros((1, 1, 3)), jnp.zeros(1, jnp.int32), hs, False)
    base = jnp.array([4.0, 3.0, 0.5])
    scan = T.height_scan(terrain, base, jnp.asarray(np.pi / 2))  # yaw 90 deg: scan x along world y
    pts = T.SCAN_POINTS
    world_x = 4.0 - pts[:, 1]
    np.testing.assert_allclose(scan, 0.3 * world_x, atol=1e-5)
    assert scan.shape == (187,)


def test_himloco_height_sampling_takes_the_lowest_of_three_neighbouring_samples():
    """HIMLoco's ``_get_heights``: floor index (px, py), then min(h[px, py], h[px + 1, py], h[px, py + 1]).
    On a step along x it reads the lower side a whole cell before the riser, where bilinear ramps; on a
    plane rising in x it reads the cell's corner, where bilinear is exact."""
    hs = 0.1
    heights = np.zeros((6, 8), np.float32)
    heights[:, 4:] = 0.2  # a 0.2 m riser between x = 0.3 and 0.4 (samples ix 3 and 4)
    heights[3, 1] = -0.1  # a pit at (x, y) = (0.1, 0.3)
    terrain = T.Terrain(jnp.asarray(heights), jnp.zeros((1, 1, 3)), jnp.zeros(1, jnp.int32), hs, False)
    xy = jnp.array([[0.35, 0.1], [0.45, 0.1], [0.05, 0.25], [0.15, 0.35], [0.05, 0.35]])
    # floor indices (ix, iy): (3, 1), (4, 1), (0, 2), (1, 3), (0, 3): the sample, +x and +y neighbours
    np.testing.assert_allclose(T.height_at(terrain, xy, "himloco"), [0.0, 0.2, 0.0, -0.1, -0.1], atol=1e-6)
    np.testing.assert_allclose(T.height_at(terrain, xy), [0.1, 0.2, -0.025, -0.025, -0.025], atol=1e-6)
    ramp = jnp.asarray(np.tile(0.3 * np.arange(8) * hs, (6, 1)).astype(np.float32))
    plane = T.Terrain(ramp, terrain.origins, terrain.col_types, hs, False)
    corner = 0.3 * np.floor(np.asarray(xy[:, 0]) / hs) * hs
    np.testing.assert_allclose(T.height_at(plane, xy, "himloco"), corner, atol=1e-6)
    with pytest.raises(ValueError, match="height sampling"):
        T.height_at(terrain, xy, "nearest")


def _q(**kw):
    z3, z12 = jnp.zeros(3), jnp.zeros(12)
    base = dict(
        command=z3,
        lin_vel=z3,
        ang_vel=z3,
        gravity=jnp.array([0.0, 0.0, -1.0]),
        q=jnp.asarray(NOMINAL_Q),
        qd=z12,
        last_qd=z12,
        tau=z12,
        action=z12,
        last_action=z12,
        last_last_action=z12,
        base_height=jnp.asarray(0.30),
        feet_pos_b=jnp.tile(jnp.array([0.0, 0.0, -0.2]), (4, 1)),
        feet_vel_b=jnp.zeros((4, 3)),
        collisions=jnp.zeros(()),
        fell=jnp.zeros(()),
        dt=0.02,
    )
    base.update(kw)
    return StepQuantities(**base)


def test_reward_terms_by_hand():
    scales = RewardScales()
    s = _q(command=jnp.array([1.0, 0.0, 0.5]), lin_vel=jnp.array([0.5, 0.0, 0.1]), ang_vel=jnp.array([0.1, 0.2, 0.0]))
    total, terms = compute_rewards(s, scales)
    dt = 0.02
    assert terms["tracking_lin_vel"] == pytest.approx(1.0 * np.exp(-0.25 / 0.25) * dt, rel=1e-5)
    assert terms["tracking_ang_vel"] == pytest.approx(0.5 * np.exp(-0.25 / 0.25) * dt, rel=1e-5)
    assert terms["lin_vel_z"] == pytest.approx(-2.0 * 0.01 * dt, rel=1e-5)
    assert terms["ang_vel_xy"] == pytest.approx(-0.05 * 0.05 * dt, rel=1e-5)
    assert terms["orientation"] == 0 and terms["base_height"] == 0 and terms["foot_clearance"] == 0
    assert float(total) == pytest.approx(float(sum(terms.values())), rel=1e-6)
    assert "termination" not in terms  # scale 0 by default
    _, t_fall = compute_rewards(_q(fell=jnp.ones(())), RewardScales(termination=-200.0))
    assert t_fall["termination"] == pytest.approx(-200.0 * dt)
    a = jnp.ones(12) * 0.5
    _, t2 = compute_rewards(
        _q(
            action=a,
            last_action=a * 0,
            qd=jnp.ones(12),
            tau=jnp.full(12, 2.0),
            base_height=jnp.asarray(0.2),
            feet_vel_b=jnp.tile(jnp.array([3.0, 4.0, 0.0]), (4, 1)),
            feet_pos_b=jnp.tile(jnp.array([0.0, 0.0, -0.1]), (4, 1)),
        ),
        scales,
    )
    assert t2["action_rate"] == pytest.approx(-0.01 * 12 * 0.25 * dt, rel=1e-5)
    assert t2["smoothness"] == pytest.approx(-0.01 * 12 * 0.25 * dt, rel=1e-5)
    assert t2["joint_power"] == pytest.approx(-2e-5 * 24 * dt, rel=1e-5)
    assert t2["dof_acc"] == pytest.approx(-2.5e-7 * 12 * (1 / 0.02) ** 2 * dt, rel=1e-5)
    assert t2["base_height"] == pytest.approx(-1.0 * 0.01 * dt, rel=1e-4)
    assert t2["foot_clearance"] == pytest.approx(-0.01 * 4 * 0.01 * 5.0 * dt, rel=1e-4)


def test_barrier_reward_shape():
    # near the middle of the range phi ~ A; at a bound phi ~ -A * e^0 = 0 - ...; outside it is strongly negative
    mid = barrier_phi(jnp.zeros(12))
    assert np.all(np.asarray(mid) > 0.9 * BARRIER_A)
    from piploco.rewards import BARRIER_BOUNDS

    high = BARRIER_BOUNDS["urdf"][1]
    at_bound = barrier_phi(jnp.asarray(high))
    np.testing.assert_allclose(at_bound, 0.0, atol=1e-3)
    beyond = barrier_phi(jnp.asarray(high) + 0.2)
    assert np.all(np.asarray(beyond) < -0.5)
    _, t = compute_rewards(_q(), RewardScales())
    assert t["barrier"] > 0


def test_barrier_reward_near_and_far_from_nominal():
    """The URDF bounds make the barrier a near-constant bonus over most of the walking range; the
    data-fitted bounds (the barrier paper's) pay the full bonus only near the nominal pose."""
    from piploco.rewards import BARRIER_BOUNDS

    low, high = BARRIER_BOUNDS["data"]
    assert np.all(low < 0) and np.all(high > 0)  # the nominal pose is inside the fitted range
    ulow, uhigh = BARRIER_BOUNDS["urdf"]
    assert np.all(low >= ulow) and np.all(high <= uhigh)  # and the range inside the joint limits
    # Poses from the nominal one (0) out to the fitted bounds and beyond, on the high side of every joint.
    fractions = [0.0, 0.5, 0.8, 0.9, 1.0, 1.2]
    poses = [jnp.asarray(f * high) for f in fractions]
    phi = {b: np.array([float(jnp.sum(barrier_phi(q, b))) for q in poses]) for b in ("urdf", "data")}
    full = 12 * BARRIER_A
    assert np.all(np.diff(phi["data"]) < 0) and np.all(np.diff(phi["urdf"]) <= 1e-6)
    # Near nominal both pay about the full bonus.
    assert phi["urdf"][0] > 0.95 * full and phi["data"][0] > 0.95 * full
    # Halfway out, URDF bounds still pay within 2 % of it, and at 90 % of the walking range over 75 %
    # (only the calves, which walk up to their limit, lose theirs).
    assert phi["urdf"][1] > 0.98 * full and phi["urdf"][3] > 0.75 * full
    # Data bounds: under 60 % of that at 90 % of the range, none at the fitted bound, a penalty beyond.
    assert phi["data"][3] < 0.6 * phi["urdf"][3]
    assert abs(phi["data"][4]) < 1e-3 and phi["data"][5] < -0.5
    # The env's term follows the config's bounds.
    s = _q(q=jnp.asarray(NOMINAL_Q + 0.9 * high))
    term = {b: compute_rewards(s.replace(barrier_bounds=b), RewardScales())[1]["barrier"] for b in ("urdf", "data")}
    assert float(term["data"]) < 0.6 * float(term["urdf"])


def test_barrier_relaxed_past_its_bound_is_finite_and_unchanged_inside():
    """Past B d = relax the barrier's exponentials continue linearly (value and slope continuous): a joint
    3.6 rad past its bound (the thighs' URDF ranges end 2.6-3.5 rad past theirs) costs a finite penalty
    instead of e^40, and inside the relaxed region the term is the paper's, bit for bit."""
    from piploco.rewards import BARRIER_B, BARRIER_BOUNDS, relaxed_exp

    x = jnp.asarray([-3.0, 0.0, 4.9, 5.0, 5.1, 40.0])
    e, de = relaxed_exp(x, 5.0)
    np.testing.assert_array_equal(np.asarray(e[:4]), np.asarray(jnp.exp(x[:4])))  # the paper's, exactly
    assert float(e[4]) == pytest.approx(np.exp(5.0) * 1.1, rel=1e-6) and float(de[4]) == pytest.approx(np.exp(5.0))
    assert float(e[5]) == pytest.approx(np.exp(5.0) * 36.0, rel=1e-6)  # linear, not e^40
    eps = 1e-3  # continuous at the join, value and slope
    lo, hi = relaxed_exp(jnp.asarray([5.0 - eps, 5.0 + eps]), 5.0)[0]
    assert float(hi - lo) / (2 * eps) == pytest.approx(np.exp(5.0), rel=1e-2)
    assert np.all(np.asarray(relaxed_exp(x)[0]) == np.asarray(jnp.exp(x)))  # relax=inf: the paper's
    low, high = BARRIER_BOUNDS["data"]
    far = jnp.asarray(high + 3.6)
    assert np.all(np.isfinite(np.asarray(barrier_phi(far, "data", 5.0))))
    assert float(jnp.min(barrier_phi(far, "data", 5.0))) > -BARRIER_A * np.exp(5.0) * (2 + BARRIER_B * 3.6)
    assert float(jnp.min(barrier_phi(far, "data"))) < -1e15  # unrelaxed: the explosion
    # The env's term: identical inside the relaxed region, finite past it, and a strong penalty still.
    near = _q(q=jnp.asarray(NOMINAL_Q + high + 0.4))  # B d = 4.4 < 5 on every joint
    terms = [
        compute_rewards(near.replace(barrier_bounds="data", barrier_relax=r), RewardScales())[1] for r in (5.0, np.inf)
    ]
    assert float(terms[0]["barrier"]) == float(terms[1]["barrier"])
    swung = _q(q=jnp.asarray(NOMINAL_Q + high + 3.6), qd=jnp.full(12, 20.0))
    t = compute_rewards(swung.replace(barrier_bounds="data", barrier_relax=5.0), RewardScales())[1]["barrier"]
    assert np.isfinite(float(t)) and -1e3 < float(t) < -1.0
