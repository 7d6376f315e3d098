"""Open-loop planning baselines: hand-computed trajectories, MLP fit and determinism."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_sample import make_sample_and_targets

from tpsdrive.eval.baselines import (
    EgoStatusMLP,
    constant_velocity,
    constant_velocity_yaw_rate,
    ego_features,
    ego_features_batch,
    expert,
)
from tpsdrive.planner.kinematic import constant_velocity_batch, constant_velocity_yaw_rate_batch
from tpsdrive.types import EgoKinematics


def kin(v, yaw_rate=0.0, a=(0.0, 0.0)) -> EgoKinematics:
    return EgoKinematics(np.array(v, float), np.array(a, float), float(yaw_rate), "can_bus")


def test_constant_velocity_straight_exact():
    out = constant_velocity(kin((10.0, 0.0)))
    assert out.shape == (6, 2)
    np.testing.assert_array_equal(out[:, 0], [5.0, 10.0, 15.0, 20.0, 25.0, 30.0])
    np.testing.assert_array_equal(out[:, 1], np.zeros(6))


def test_constant_velocity_lateral_component():
    out = constant_velocity(kin((3.0, -1.0)))
    np.testing.assert_allclose(out, np.outer(0.5 * np.arange(1, 7), [3.0, -1.0]), atol=0, rtol=0)


def test_cv_yaw_rate_matches_closed_form_circle():
    v, w = 10.0, 0.5
    out = constant_velocity_yaw_rate(kin((v, 0.0), w))
    t = 0.5 * np.arange(1, 7)
    r = v / w  # radius 20 m, centre (0, 20): turning left
    expected = np.column_stack([r * np.sin(w * t), r * (1.0 - np.cos(w * t))])
    np.testing.assert_allclose(out, expected, atol=1e-9, rtol=0)
    # every waypoint lies on the circle, and the arc length is v t
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1] - r), r, atol=1e-9)
    np.testing.assert_allclose(r * np.arctan2(out[:, 0], r - out[:, 1]), v * t, atol=1e-9)


def test_cv_yaw_rate_rotated_initial_velocity_and_right_turn():
    # velocity along +y, turning right (w < 0): circle centred at (r, 0) with r = v/|w|
    v, w = 4.0, -0.4
    out = constant_velocity_yaw_rate(kin((0.0, v), w))
    t = 0.5 * np.arange(1, 7)
    r = v / abs(w)
    expected = np.column_stack([r * (1.0 - np.cos(abs(w) * t)), r * np.sin(abs(w) * t)])
    np.testing.assert_allclose(out, expected, atol=1e-9, rtol=0)


def test_zero_and_tiny_yaw_rate_equal_cv():
    for w in (0.0, 1e-7, -5e-7):
        k = kin((7.0, 0.3), w)
        np.testing.assert_array_equal(constant_velocity_yaw_rate(k), constant_velocity(k))
    # just above the threshold the arc is still continuous with the straight line
    k = kin((7.0, 0.3), 2e-6)
    np.testing.assert_allclose(constant_velocity_yaw_rate(k), constant_velocity(k), atol=1e-4)


def test_batch_helpers_match_single():
    vel = np.array([[10.0, 0.0], [3.0, 1.0], [0.0, 0.0]])
    w = np.array([0.5, 0.0, 1.0])
    batch = constant_velocity_yaw_rate_batch(vel, w)
    assert batch.shape == (3, 6, 2)
    for i in range(3):
        np.testing.assert_array_equal(batch[i], constant_velocity_yaw_rate(kin(vel[i], w[i])))
        np.testing.assert_array_equal(constant_velocity_batch(vel)[i], constant_velocity(kin(vel[i])))
    with pytest.raises(ValueError):
        constant_velocity_yaw_rate_batch(vel, w[:2])


def test_ego_features_and_expert():
    sample, targets = make_sample_and_targets()
    f = ego_features(sample)
    np.testing.assert_array_equal(f, [5.0, 0.0, 0.1, 0.0, 0.02, 0.0, 1.0, 0.0])  # command 1 = left
    assert ego_features_batch([sample, sample]).shape == (2, 8)
    gt = expert(targets)
    assert gt.shape == (6, 2)
    np.testing.assert_array_equal(gt, targets.trajectory.poses[:6, :2])


def _linear_data(n=64, seed=0):
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 8))
    x[:, :5] = rng.normal(size=(n, 5))
    x[np.arange(n), 5 + rng.integers(0, 3, n)] = 1.0
    w = rng.normal(size=(8, 12))
    y = (x @ w).reshape(n, 6, 2)
    return x, y


def test_mlp_fits_linear_relation_and_is_reproducible():
    x, y = _linear_data()
    m1 = EgoStatusMLP(hidden=32)
    losses = m1.fit(x, y, steps=300, lr=1e-2, seed=3)
    assert len(losses) == 300
    assert losses[-1] < 0.05 * losses[0]
    pred = m1.predict(x)
    assert pred.shape == (64, 6, 2)
    assert np.mean((pred - y) ** 2) < 0.05 * np.mean(y ** 2)
    assert m1.predict(x[0]).shape == (6, 2)

    m2 = EgoStatusMLP(hidden=32)
    m2.fit(x, y, steps=300, lr=1e-2, seed=3)
    np.testing.assert_array_equal(m2.predict(x), pred)
    assert m2.losses == losses

    m3 = EgoStatusMLP(hidden=32)
    m3.fit(x, y, steps=5, lr=1e-2, seed=4)
    m4 = EgoStatusMLP(hidden=32)
    m4.fit(x, y, steps=5, lr=1e-2, seed=3)
    assert not np.array_equal(m3.predict(x), m4.predict(x))


def test_mlp_input_checks():
    m = EgoStatusMLP()
    with pytest.raises(RuntimeError):
        m.predict(np.zeros((1, 8)))
    with pytest.raises(ValueError):
        m.fit(np.zeros((4, 7)), np.zeros((4, 6, 2)), steps=1)
    with pytest.raises(ValueError):
        m.fit(np.zeros((4, 8)), np.zeros((4, 6, 3)), steps=1)
