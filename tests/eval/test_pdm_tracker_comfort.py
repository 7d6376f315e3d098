"""PDM tracker (interpolation, LQR + kinematic bicycle) and comfort checks (C, HC, EC), docs/metrics.md §3.

Independent references written here from the definitions: the lateral LQR as nuPlan states it
(products of the N per-step 3x3 matrices), the reference-profile fits as nuPlan states them (its
unknowns and design matrices, solved with lstsq), and the comfort series straight from
``scipy.signal.savgol_filter``. Hand cases pin the strict bounds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import savgol_filter

from tpsdrive.constants import EGO_WHEELBASE_M
from tpsdrive.eval.pdm import tracker as T
from tpsdrive.eval.pdm.comfort import (
    COMFORT_CHECKS,
    comfort_checks,
    comfort_ok,
    comfort_series,
    extended_comfort_ok,
    extended_comfort_rms,
    history_comfort_ok,
)
from tpsdrive.eval.pdm.scene import PDMEgo
from tpsdrive.eval.pdm.tracker import (
    STATE_DIM,
    TrackerConfig,
    initial_state,
    interpolate_plan,
    simulate_plans,
    track,
)
from tpsdrive.eval.pdm.tracker import StateIndex as S

DT = 0.1
PLAN_T = np.arange(1, 9) * 0.5  # (8,) plan times
CHECK = {name: i for i, name in enumerate(COMFORT_CHECKS)}


def _ego(v=10.0, a=0.0, w=0.0, ay=0.0, past=None) -> PDMEgo:
    return PDMEgo(velocity=np.array([v, 0.0]), acceleration=np.array([a, ay]), yaw_rate=w,
                  past=np.zeros((0, 8)) if past is None else past)


def _straight(v=10.0) -> np.ndarray:
    return np.stack([v * PLAN_T, 0 * PLAN_T, 0 * PLAN_T], -1)[None]  # (1, 8, 3)


def _arc(radius, v=10.0) -> np.ndarray:
    th = v * PLAN_T / radius
    return np.stack([radius * np.sin(th), radius * (1 - np.cos(th)), th], -1)[None]  # (1, 8, 3), left turn


def _errors(states, reference):
    """Lateral / longitudinal position error and heading error (B, T) in the reference pose frame."""
    d = states[..., :2] - reference[..., :2]
    c, s = np.cos(reference[..., 2]), np.sin(reference[..., 2])
    return -d[..., 0] * s + d[..., 1] * c, d[..., 0] * c + d[..., 1] * s, states[..., S.YAW] - reference[..., 2]


def _random_plans(n, seed=0):
    """Plausible varied plans: speeds 2..15 m/s, accelerations, curvatures up to 1/15 m."""
    rng = np.random.default_rng(seed)
    v0, acc, kappa = rng.uniform(2, 15, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-1 / 15, 1 / 15, n)
    t = np.arange(1, 401) * 0.01
    v = np.maximum(v0[:, None] + acc[:, None] * t, 0.5)
    yaw = np.cumsum(v * kappa[:, None] * 0.01, 1)
    x, y = np.cumsum(v * np.cos(yaw) * 0.01, 1), np.cumsum(v * np.sin(yaw) * 0.01, 1)
    idx = np.arange(49, 400, 50)
    return np.stack([x[:, idx], y[:, idx], yaw[:, idx]], -1)  # (n, 8, 3)


def _states(ax=0.0, ay=0.0, yaw=0.0, n=41) -> np.ndarray:
    """(1, n, STATE_DIM) states with given AX, AY, YAW series (scalars broadcast); other columns 0."""
    st = np.zeros((1, n, STATE_DIM))
    st[0, :, S.AX], st[0, :, S.AY], st[0, :, S.YAW] = ax, ay, yaw
    return st


# --- interpolation ---


def test_interpolation_hits_the_knots_exactly_and_starts_at_zero():
    plans = _random_plans(4)
    ref = interpolate_plan(plans)
    assert ref.shape == (4, 41, 3)
    assert np.array_equal(ref[:, 0], np.zeros((4, 3)))
    assert np.array_equal(ref[:, 5::5], plans)  # bit for bit at 0.5 s, 1.0 s, .., 4 s
    assert np.allclose(ref[:, 2], 0.4 * plans[:, 0])  # linear from the current pose
    assert np.allclose(ref[:, 13], 0.4 * plans[:, 1] + 0.6 * plans[:, 2])


def test_interpolation_turns_the_short_way_across_pi():
    plan = _straight()
    plan[0, :, 2] = np.linspace(0.5, 3.1, 8)
    plan[0, 4:, 2] -= 2 * math.pi  # a heading series that jumps from ~3 to ~-3
    ref = interpolate_plan(plan)
    assert np.abs(np.diff(ref[0, :, 2])).max() < 0.2
    assert np.allclose(np.mod(ref[0, 5::5, 2] - plan[0, :, 2], 2 * math.pi), 0.0, atol=1e-12)


def test_interpolation_rejects_bad_shapes():
    with pytest.raises(ValueError, match="expected"):
        interpolate_plan(np.zeros((2, 6, 3)))


# --- tracking quality ---


def test_straight_constant_speed_plan_is_tracked_exactly():
    states = simulate_plans(_straight(10.0), _ego(10.0))
    lat, lon, head = _errors(states, interpolate_plan(_straight(10.0)))
    assert np.abs(lat).max() < 0.01 and np.abs(lon).max() < 0.01 and np.abs(head).max() < 1e-9
    assert np.abs(states[0, :, S.VX] - 10.0).max() < 1e-9


def test_speed_mismatch_converges_without_lateral_drift():
    states = simulate_plans(_straight(10.0), _ego(7.0))
    assert abs(states[0, -1, S.VX] - 10.0) < 0.5  # measured: 9.98 m/s after 4 s
    assert np.abs(states[0, :, S.Y]).max() < 1e-9
    assert (np.diff(states[0, :, S.VX]) > -1e-9).all()  # speeds up monotonically


@pytest.mark.parametrize("radius, tol_lat, tol_head", [(50.0, 0.25, 0.02), (20.0, 0.5, 0.04)])
def test_constant_curvature_arc_is_tracked_within_tolerance(radius, tol_lat, tol_head):
    # ego already turning at the arc's yaw rate; measured max errors: R=50 m lat 0.17 m, heading
    # 0.012 rad; R=20 m lat 0.37 m, heading 0.029 rad (forward Euler drifts outward and the weak
    # lateral weight q=1 of nuPlan's LQR holds an offset; the chord interpolation adds 6 cm at R=50)
    plan = _arc(radius)
    states = simulate_plans(plan, _ego(10.0, w=10.0 / radius))
    lat, lon, head = _errors(states, interpolate_plan(plan))
    assert np.abs(lat).max() < tol_lat
    assert np.abs(lon).max() < tol_lat
    assert np.abs(head).max() < tol_head
    assert np.abs(states[0, :, S.VX] - 10.0).max() < 0.1
    assert np.abs(states[0, 10:, S.YAW_RATE] - 10.0 / radius).max() < 0.1 * 10.0 / radius


def test_arc_from_straight_initial_state_still_converges():
    plan = _arc(50.0)
    states = simulate_plans(plan, _ego(10.0, w=0.0))
    lat, _, _ = _errors(states, interpolate_plan(plan))
    assert np.abs(lat).max() < 1.0  # measured 0.79 m, 0.23 m over the last 0.5 s
    assert np.abs(lat[0, -5:]).max() < np.abs(lat).max()  # the error shrinks again


def test_standstill_stays_put():
    states = simulate_plans(np.zeros((1, 8, 3)), _ego(0.0))
    assert np.array_equal(states, np.zeros_like(states))


# --- kinematics, batching, initial state, limits ---


@pytest.mark.parametrize("lateral_accel", ["centripetal", "navsim"])
def test_states_satisfy_the_integrated_kinematics(lateral_accel):
    plans = _random_plans(6, seed=1)
    cfg = TrackerConfig(lateral_accel=lateral_accel)
    st = simulate_plans(plans, _ego(8.0, a=0.5, w=0.1, ay=0.7), config=cfg)
    x, y, yaw, v, ax = (st[..., c] for c in (S.X, S.Y, S.YAW, S.VX, S.AX))
    assert np.allclose(np.diff(x, axis=1), DT * v[:, :-1] * np.cos(yaw[:, :-1]), atol=1e-12)
    assert np.allclose(np.diff(y, axis=1), DT * v[:, :-1] * np.sin(yaw[:, :-1]), atol=1e-12)
    assert np.allclose(np.diff(yaw, axis=1), DT * st[:, :-1, S.YAW_RATE], atol=1e-12)
    assert np.allclose(np.diff(v, axis=1), DT * ax[:, 1:], atol=1e-12)
    assert np.allclose(st[..., S.YAW_RATE], v * np.tan(st[..., S.STEER]) / EGO_WHEELBASE_M, atol=1e-12)
    assert np.array_equal(st[..., S.VY], np.zeros_like(v))
    assert np.abs(st[..., S.STEER]).max() <= math.pi / 3
    if lateral_accel == "centripetal":
        assert np.allclose(st[..., S.AY], v * st[..., S.YAW_RATE], atol=1e-12)
    else:  # navsim: the measured value at row 0, nothing after
        assert np.all(st[:, 0, S.AY] == 0.7) and not st[:, 1:, S.AY].any()


def test_batched_equals_one_proposal_at_a_time():
    plans = _random_plans(7, seed=2)
    ego = _ego(9.0, a=-0.3, w=0.05)
    together = simulate_plans(plans, ego)
    alone = np.concatenate([simulate_plans(plans[i:i + 1], ego) for i in range(len(plans))])
    assert np.allclose(together, alone, rtol=0, atol=1e-12)


def test_initial_state_from_the_ego():
    row = initial_state(_ego(10.0, a=0.8, w=0.2))
    assert row[S.VX] == 10.0 and row[S.AX] == 0.8 and row[S.X] == row[S.Y] == row[S.YAW] == 0.0
    assert row[S.STEER] == pytest.approx(math.atan(EGO_WHEELBASE_M * 0.2 / 10.0))
    assert row[S.YAW_RATE] == pytest.approx(0.2)  # the steering reproduces the logged yaw rate
    assert row[S.AY] == pytest.approx(2.0)
    assert initial_state(_ego(0.05, w=0.3))[S.STEER] == 0.0  # standstill: no steering angle
    assert initial_state(_ego(1.0, w=5.0))[S.STEER] == pytest.approx(math.pi / 3)  # clipped


def test_model_step_lags_the_commands_like_navsim():
    cfg = TrackerConfig(wheelbase=EGO_WHEELBASE_M)  # (the inner step takes a resolved config)
    state = np.zeros((STATE_DIM, 2))
    state[S.VX], state[S.AX], state[S.STEER] = [10.0, 5.0], [1.0, -2.0], [0.1, -0.2]
    state[S.YAW_RATE] = state[S.VX] * np.tan(state[S.STEER]) / EGO_WHEELBASE_M
    out = np.empty_like(state)
    T._propagate(state, np.array([4.0, 0.0]), np.array([0.3, -1.0]), DT, cfg, out=out)
    # first-order lags: accel time constant 0.2 s, steering 0.05 s (navsim's low-pass filters)
    assert np.allclose(out[S.AX], state[S.AX] + DT / (DT + 0.2) * (np.array([4.0, 0.0]) - state[S.AX]))
    assert np.allclose(out[S.STEER], state[S.STEER] + DT * DT / (DT + 0.05) * np.array([0.3, -1.0]))
    assert np.allclose(out[S.VX], state[S.VX] + DT * out[S.AX])


def test_configured_limits_are_applied_and_kinematics_still_hold():
    plan = _straight(10.0)
    plan[0, :, 0] = np.where(PLAN_T < 1, 10 * PLAN_T - 5 * PLAN_T**2, 5.0)  # stop from 10 m/s within 1 s
    cfg = TrackerConfig(min_acceleration=-3.0, max_acceleration=2.0, max_steering_rate=0.1)
    st = simulate_plans(plan, _ego(10.0), config=cfg)
    assert st[0, 1:, S.AX].min() >= -3.0 - 1e-12 and st[0, 1:, S.AX].min() < -2.9
    assert np.allclose(np.diff(st[0, :, S.VX]), DT * st[0, 1:, S.AX], atol=1e-12)
    turn = simulate_plans(_arc(15.0), _ego(10.0), config=cfg)
    assert np.abs(np.diff(turn[0, :, S.STEER])).max() <= 0.1 * DT + 1e-12


@pytest.mark.parametrize("kwargs, field", [
    ({"q_lateral": (1.0, -1.0, 0.0)}, "q_lateral"),
    ({"tracking_horizon": 1}, "tracking_horizon"),
    ({"r_longitudinal": 0.0}, "r_longitudinal"),
    ({"max_steering_angle": 2.0}, "max_steering_angle"),
    ({"min_acceleration": 1.0}, "min_acceleration"),
    ({"lateral_accel": "rear"}, "lateral_accel"),
])
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"TrackerConfig.{field}="):
        TrackerConfig(**kwargs)


def test_track_rejects_bad_reference():
    with pytest.raises(ValueError, match="reference has shape"):
        track(np.zeros((2, 41, 2)), _ego())


# --- the controller and the fits against nuPlan's own formulation ---


def test_lateral_lqr_closed_form_equals_the_product_of_step_matrices():
    rng = np.random.default_rng(3)
    cfg, n, batch = TrackerConfig(wheelbase=EGO_WHEELBASE_M), TrackerConfig().tracking_horizon, 9
    state = np.zeros((STATE_DIM, batch))
    state[S.X], state[S.Y], state[S.YAW] = rng.normal(0, 1, (3, batch))
    state[S.VX], state[S.STEER] = rng.uniform(0.5, 20, batch), rng.uniform(-0.5, 0.5, batch)
    ref_pose = rng.normal(0, 1, (batch, 3))
    accel = rng.uniform(-3, 3, batch)
    curvature = rng.uniform(-0.1, 0.1, (batch, 25))
    k = 18  # near the end: the horizon runs past the last curvature, which repeats
    moments = T._curvature_moments(curvature, n)[:, :, k]
    frame = np.stack([ref_pose[:, 0], ref_pose[:, 1], ref_pose[:, 2], np.sin(ref_pose[:, 2]), np.cos(ref_pose[:, 2])])
    got = T._lateral_command(state, frame, accel, moments, DT, cfg)

    want = np.empty(batch)
    q, r, L = np.diag(cfg.q_lateral), cfg.r_lateral, EGO_WHEELBASE_M
    for b in range(batch):
        dx, dy = state[S.X, b] - ref_pose[b, 0], state[S.Y, b] - ref_pose[b, 1]
        h = ref_pose[b, 2]
        e0 = np.array([-dx * math.sin(h) + dy * math.cos(h),
                       math.atan2(math.sin(state[S.YAW, b] - h), math.cos(state[S.YAW, b] - h)), state[S.STEER, b]])
        A, B, g = np.eye(3), np.zeros(3), np.zeros(3)
        for j in range(n):
            v = state[S.VX, b] + accel[b] * DT * j
            kap = curvature[b, min(k + j, curvature.shape[1] - 1)]
            step = np.array([[1, v * DT, 0], [0, 1, v * DT / L], [0, 0, 1]])
            A, B, g = step @ A, step @ B + np.array([0, 0, DT]), step @ g + np.array([0, -v * kap * DT, 0])
        free = A @ e0 + g
        free[1:] = np.arctan2(np.sin(free[1:]), np.cos(free[1:]))
        want[b] = -(B @ q @ free) / (B @ q @ B + r)
    assert np.allclose(got, want, rtol=1e-10, atol=1e-12)


def test_reference_profiles_equal_nuplans_least_squares():
    plans = _random_plans(3, seed=4)
    ref = interpolate_plan(plans)
    cfg = TrackerConfig(wheelbase=EGO_WHEELBASE_M)
    speed, curvature = T.reference_profiles(ref, DT, cfg)
    m = ref.shape[1] - 1
    integ = np.tril(np.full((m, m), DT))
    integ[:, 0] = 1.0  # profile = integ @ (initial value, derivatives)
    for b in range(len(ref)):
        disp, h = np.diff(ref[b, :, :2], axis=0), ref[b, :-1, 2]
        design = np.zeros((2 * m, m))  # displacement_k = dt * v_k * (cos h_k, sin h_k), v = integ @ theta
        design[0::2], design[1::2] = DT * np.cos(h)[:, None] * integ, DT * np.sin(h)[:, None] * integ
        jerk = np.zeros((m - 2, m))
        jerk[np.arange(m - 2), np.arange(1, m - 1)], jerk[np.arange(m - 2), np.arange(2, m)] = -1, 1
        theta = np.linalg.lstsq(np.vstack([design, math.sqrt(cfg.jerk_penalty) * jerk]),
                                np.concatenate([disp.reshape(-1), np.zeros(m - 2)]), rcond=None)[0]
        v = integ @ theta
        assert np.allclose(speed[b], v, atol=1e-8)

        dh = np.diff(ref[b, :, 2])
        design = DT * v[:, None] * integ  # dh_k = dt * v_k * kappa_k, kappa = integ @ phi
        pen = np.diag(np.sqrt(np.r_[cfg.initial_curvature_penalty, np.full(m - 1, cfg.curvature_rate_penalty)]))
        phi = np.linalg.lstsq(np.vstack([design, pen]), np.concatenate([dh, np.zeros(m)]), rcond=None)[0]
        assert np.allclose(curvature[b], integ @ phi, atol=1e-7)


def test_fitted_profiles_of_an_arc():
    speed, curvature = T.reference_profiles(interpolate_plan(_arc(50.0)), DT, TrackerConfig())
    assert np.allclose(curvature, 1 / 50.0, atol=1e-4)
    assert np.allclose(speed[:, 5:], 10.0, atol=0.02)  # chord speed 9.989 m/s


# --- comfort C ---


def test_smooth_drives_are_comfortable():
    plans = np.concatenate([_straight(10.0), _arc(50.0), _straight(3.0)])
    ego = [_ego(10.0), _ego(10.0, w=0.2), _ego(3.0)]
    states = np.concatenate([simulate_plans(p[None], e) for p, e in zip(plans, ego)])
    assert comfort_ok(states).all()


def test_harsh_brake_fails_on_longitudinal_acceleration():
    plan = _straight(10.0)
    plan[0, :, 0] = np.where(PLAN_T < 1, 10 * PLAN_T - 5 * PLAN_T**2, 5.0)  # stop from 10 m/s within 1 s
    states = simulate_plans(plan, _ego(10.0))
    checks = comfort_checks(states)[0]
    assert not checks[CHECK["lon_accel"]]
    assert not comfort_ok(states)[0]


@pytest.mark.parametrize("name, column, inside, outside", [
    ("lon_accel", S.AX, 2.39, 2.41),
    ("lon_accel", S.AX, -4.04, -4.06),
    ("lat_accel", S.AY, 4.88, 4.90),
    ("lat_accel", S.AY, -4.88, -4.90),
])
def test_constant_acceleration_just_inside_passes_just_outside_fails(name, column, inside, outside):
    for value, ok in ((inside, True), (outside, False)):
        st = _states()
        st[0, :, column] = value
        assert bool(comfort_checks(st)[0, CHECK[name]]) is ok, (name, value)


def test_bounds_are_strict():
    assert not comfort_checks(_states(ax=2.40))[0, CHECK["lon_accel"]]
    assert not comfort_checks(_states(ay=4.89))[0, CHECK["lat_accel"]]
    assert comfort_checks(_states(ax=2.40 - 1e-7))[0, CHECK["lon_accel"]]


def test_jerk_yaw_rate_and_yaw_accel_flip_at_their_bounds():
    t = np.arange(41) * DT
    # jerk: whole-sequence windows (metrics.md) fit one quadratic, so a pure ramp of slope s reads
    # a jerk of exactly s at every row; scale the ramp to put it just inside / outside the bound.
    for name, ramp, bound in (("lon_jerk", t - 2, 4.13), ("jerk", 3.0 + t, 8.37)):  # jerk: d/dt hypot(ax, ay)
        unit = _states(ax=t - 2 if name == "lon_jerk" else t)
        gain = np.abs(comfort_series(unit)[name]).max()
        assert gain == pytest.approx(1.0, abs=1e-6)
        for factor, ok in ((0.998, True), (1.002, False)):
            slope = factor * bound / gain
            st = _states(ax=slope * (t - 2)) if name == "lon_jerk" else _states(ax=3.0 + slope * t)
            assert bool(comfort_checks(st)[0, CHECK[name]]) is ok, (name, factor)
    for w, ok in ((0.94, True), (0.96, False), (-0.96, False)):
        assert bool(comfort_checks(_states(yaw=w * t))[0, CHECK["yaw_rate"]]) is ok
    for a, ok in ((1.92, True), (1.94, False)):
        assert bool(comfort_checks(_states(yaw=0.5 * a * (t - 2) ** 2))[0, CHECK["yaw_accel"]]) is ok


def test_comfort_series_follow_the_metrics_md_filters():
    rng = np.random.default_rng(5)
    st = np.zeros((3, 41, STATE_DIM))
    st[..., S.AX], st[..., S.AY] = rng.normal(0, 1, (2, 3, 41))
    st[..., S.YAW] = np.cumsum(rng.normal(0, 0.05, (3, 41)), 1) + 3.0  # crosses +pi: unwrapping matters
    st[..., S.YAW] = np.arctan2(np.sin(st[..., S.YAW]), np.cos(st[..., S.YAW]))
    got = comfort_series(st)

    def sg(x, w, o, d=0):
        return np.round(savgol_filter(x, w, o, deriv=d, delta=DT, axis=-1), 8)

    ax, ay, yaw = st[..., S.AX], st[..., S.AY], np.unwrap(st[..., S.YAW], axis=-1)
    want = {"lon_accel": sg(ax, 41, 2), "lat_accel": sg(ay, 41, 2),
            "jerk": sg(sg(np.hypot(ax, ay), 41, 2), 41, 2, 1),  # metrics.md: whole-sequence windows
            "lon_jerk": sg(sg(ax, 41, 2), 41, 2, 1),
            "yaw_rate": sg(yaw, 5, 2, 1), "yaw_accel": sg(yaw, 5, 3, 2)}
    for name in COMFORT_CHECKS:
        assert np.allclose(got[name], want[name], atol=1e-7), name


# --- comfort HC ---


def _past(ax=None, yaw=None, n=20):
    """(n, 8) past rows of a straight drive at 10 m/s with the given longitudinal accelerations / headings."""
    t = -np.arange(n, 0, -1) * DT
    ax = np.zeros(n) if ax is None else ax
    yaw = np.zeros(n) if yaw is None else yaw
    return np.stack([t, 10 * t, 0 * t, yaw, np.full(n, 10.0), 0 * t, ax, 0 * t], -1)


def test_history_with_a_heading_spike_fails_while_the_plan_alone_passes():
    states = simulate_plans(np.concatenate([_straight(10.0), _arc(50.0)]), _ego(10.0))
    kink = _past(yaw=np.r_[np.full(12, 0.1), np.zeros(8)])  # a 0.1 rad heading jump 0.8 s ago
    assert comfort_ok(states).all()
    assert not history_comfort_ok(kink, states).any()
    assert history_comfort_ok(_past(), states).all()


def test_history_whole_window_smoothing_absorbs_short_acceleration_spikes():
    # Pins the v1 definition (docs/metrics.md: accelerations smoothed over the whole sequence, here
    # 61 rows): a 1 s brake at -6 m/s^2 or +-3 m/s^2 chatter in the past does not fail HC. (navsim
    # v2's own HC smooths with window 8 and would fail the brake.)
    states = simulate_plans(_straight(10.0), _ego(10.0))
    brake = _past(ax=np.r_[np.zeros(10), np.full(10, -6.0)])
    chatter = _past(ax=np.r_[np.zeros(10), 3.0 * (-1.0) ** np.arange(10)])
    assert history_comfort_ok(brake, states).all() and history_comfort_ok(chatter, states).all()
    assert not history_comfort_ok(_past(ax=np.full(20, -6.0)), states).any()  # a sustained one fails


def test_history_without_past_is_comfort():
    states = simulate_plans(_straight(10.0), _ego(10.0))
    assert np.array_equal(history_comfort_ok(np.zeros((0, 8)), states), comfort_ok(states))


def test_history_rejects_a_gap_before_now():
    past = _past(n=5)
    past[:, 0] -= 0.3  # ends at -0.4 s, not -0.1 s
    with pytest.raises(ValueError, match="not spaced"):
        history_comfort_ok(past, simulate_plans(_straight(), _ego()))


# --- comfort EC ---


def test_ec_identical_constant_speed_plans_pass():
    states = simulate_plans(_straight(10.0), _ego(10.0))
    assert extended_comfort_ok(states, states)[0]
    assert np.allclose(extended_comfort_rms(states, states), 0.0, atol=1e-9)


def test_ec_compares_the_same_times():
    # one lively motion of 46 rows: this plan is rows 5..45, the previous plan rows 0..40. The
    # overlaps then coincide exactly; shifting the wrong way would not.
    t = np.arange(46) * DT
    motion = _states(ax=3 * np.sin(2 * np.pi * t / 2), ay=2 * np.cos(2 * np.pi * t / 1.5), yaw=0.3 * np.sin(t * 3), n=46)
    now, prev = motion[:, 5:], motion[:, :41]
    assert np.allclose(extended_comfort_rms(now, prev), 0.0, atol=1e-9)
    assert extended_comfort_ok(now, prev)[0]
    assert not extended_comfort_ok(prev, now)[0]
    moved = prev.copy()  # the same plan in another frame: EC reads nothing frame-dependent
    moved[..., S.X] += 7.0
    moved[..., S.YAW] += 2.9
    assert np.allclose(extended_comfort_rms(now, moved), 0.0, atol=1e-9)


def test_ec_features_follow_navsims_filters():
    # against a motionless previous plan (all features 0) the RMS is that of this plan's features
    rng = np.random.default_rng(6)
    now = _states(ax=rng.normal(0, 1, 41), ay=rng.normal(0, 1, 41), yaw=np.cumsum(rng.normal(0, 0.05, 41)))
    still = _states()

    def sg(x, w, o, d=0):
        return np.round(savgol_filter(x, w, o, deriv=d, delta=DT), 8)

    n = 36  # overlap: this plan's rows 0..35
    accel = sg(np.hypot(now[0, :n, S.AX], now[0, :n, S.AY]), 8, 2)  # magnitude, window 8
    yaw = now[0, :n, S.YAW]
    want = [accel, sg(accel, 15, 2, 1), sg(yaw, 5, 2, 1), sg(yaw, 5, 2, 2)]  # yaw accel: order 2 in EC
    got = extended_comfort_rms(now, still)[0]
    assert np.allclose(got, [np.sqrt(np.mean(f**2)) for f in want], rtol=1e-9)


def test_ec_fails_when_the_speed_profile_changes():
    now = simulate_plans(_straight(10.0), _ego(10.0))
    brake = _straight(10.0)
    brake[0, :, 0] = 10 * PLAN_T - 1.5 * PLAN_T**2  # the plan 0.5 s earlier braked at 3 m/s^2
    prev = simulate_plans(brake, _ego(10.0))
    rms = extended_comfort_rms(now, prev)[0]
    assert rms[0] > 0.7  # acceleration
    assert not extended_comfort_ok(now, prev)[0]


def test_ec_broadcasts_one_previous_plan_over_proposals():
    plans = np.concatenate([_straight(10.0), _arc(50.0), _straight(12.0)])
    states = simulate_plans(plans, _ego(10.0))
    one = extended_comfort_ok(states, states[:1])
    each = np.array([extended_comfort_ok(states[i:i + 1], states[:1])[0] for i in range(3)])
    assert np.array_equal(one, each)
    with pytest.raises(ValueError, match="prev_states has shape"):
        extended_comfort_ok(states, states[:2])
