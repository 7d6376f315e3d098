"""Comfort checks on simulated ego states: C / HC (NAVSIM v1 / v2) and EC (NAVSIM v2), docs/metrics.md §3.

Input: states (B, T, STATE_DIM) from ``tracker.track`` — rows at spacing dt (0.1 s), ego rear-axle
frame at the keyframe, columns ``StateIndex``. Only AX, AY (ego-frame accelerations, m/s^2) and
YAW (rad) are read. All filters are ``scipy.signal.savgol_filter`` along time with its default
``mode="interp"`` (the window's polynomial fit at the edges), derivatives with ``delta=dt``, and
every derived series is rounded to 8 decimals before use, as navsim does.

C (``comfort_ok``; navsim ``pdm_comfort_metrics.ego_is_comfortable``), all six must hold at every
row, bounds strict (navsim's ``_within_bound``: min < value < max):

=====================  ==========================================================  ==============
check                  series                                                      bound
=====================  ==========================================================  ==============
longitudinal accel     SG(AX; order 2, window W)                                   (-4.05, 2.40)
lateral accel          SG(AY; order 2, window W), signed                           (-4.89, 4.89)
|jerk|                 SG'(SG(hypot(AX, AY); order 2, window W); order 2, win W)   (-8.37, 8.37)
longitudinal jerk      SG'(SG(AX; order 2, window W); order 2, window W)           (-4.13, 4.13)
yaw rate               SG'(unwrap(YAW); order 2, window 5)                         (-0.95, 0.95)
yaw acceleration       SG''(unwrap(YAW); order 3, window 5)                        (-1.93, 1.93)
=====================  ==========================================================  ==============

W is the whole sequence (41 rows for a plan), as docs/metrics.md defines it ("|jerk|" is the
derivative of the acceleration *magnitude* hypot(AX, AY), a signed quantity checked against
+-8.37, not the norm of a jerk vector). That is ``rules="metrics_md"``, the project's. navsim's
code differs in its windows and, from v2.0, in the point the accelerations are taken at
(``rules=``, read in navsim's ``pdm_comfort_metrics.py`` at the tags v1.1 and v2.2):

=============  =========================  ==============================  =================================
rules          lon / lat accel            |jerk|, lon jerk                yaw rate, yaw accel
=============  =========================  ==============================  =================================
metrics_md     SG(rear axle; W)           SG'(SG(.; W); W)                window 5 (order 2 / order 3)
navsim_v1      SG(rear axle; T)           SG'(SG(.; 8); T)                window 5
navsim_v2      SG(centre; 8)              SG'(SG(.; 8); 15)               window 5
=============  =========================  ==============================  =================================

(T = the sequence's length, even or odd; the jerk's pre-smoothing window 8 is the default that
``_extract_ego_jerk`` leaves in place; the yaw checks' window 5 likewise.) navsim_v2's centre
accelerations: ``centre_acceleration``; |jerk| stays on the rear axle's hypot(AX, AY) in both.

HC (``history_comfort_ok``): the same six checks on the past ego states followed by each
proposal's states (the keyframe row once), with W = the whole length made odd. With W that long
the acceleration checks are forgiving: a 1 s brake at -6 m/s^2 in a 2 s past is smoothed below
the bound (the window-5 heading checks still catch short swerves).

EC (``extended_comfort_ok``; navsim v2 ``ego_is_two_frame_extended_comfort``, applied by
``SceneAggregator._compute_two_frame_comfort``): the plan made 0.5 s earlier is simulated from
the ego state then; its rows ``shift..T-1`` and this plan's rows ``0..T-1-shift`` cover the same
times. On each overlap separately (length n = T - shift = 36) four series are computed, and the
RMS over time of their difference must be <= (0.7, 0.5, 0.1, 0.1) (non-strict):

- acceleration: SG(hypot(AX, AY); order 2, window 8) — the *magnitude*, not AX;
- jerk: SG'(that; order 2, window min(15, n));
- yaw rate: SG'(unwrap(YAW); order 2, window 5);
- yaw acceleration: SG''(unwrap(YAW); order **2**, window 5) (navsim's feature extractor does not
  pass the order 3 used by C).

Nothing EC reads depends on the frame: AX, AY are ego-frame quantities and a constant heading
offset vanishes in the derivatives, so ``prev_states`` may be expressed in either keyframe's frame.

Lateral acceleration: the tracker writes AY = v * yaw_rate by default. navsim's bicycle model
writes AY = 0 for every simulated row (row 0 is the measured value), so in navsim the lateral check
and the lateral part of |jerk| / EC acceleration see only row 0; ``TrackerConfig(lateral_accel=
"navsim")`` reproduces that. HC under the navsim rules pads with navsim's past rows only
(``navsim_history_rows``: -1.5 .. -0.2 s).

References: navsim (github.com/autonomousvision/navsim), ``navsim/planning/simulation/planner/
pdm_planner/scoring/pdm_comfort_metrics.py`` (v1 and v2) and ``scene_aggregator.py`` (v2);
thresholds from nuPlan's comfort metrics. Facts were read there; the code is written here.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from tpsdrive.eval.pdm.scene import PDM_DT_S
from tpsdrive.eval.pdm.tracker import STATE_DIM, StateIndex

# C / HC bounds (strict)
MIN_LON_ACCEL = -4.05  # [m/s^2]
MAX_LON_ACCEL = 2.40  # [m/s^2]
MAX_ABS_LAT_ACCEL = 4.89  # [m/s^2]
MAX_ABS_JERK = 8.37  # [m/s^3]
MAX_ABS_LON_JERK = 4.13  # [m/s^3]
MAX_ABS_YAW_RATE = 0.95  # [rad/s]
MAX_ABS_YAW_ACCEL = 1.93  # [rad/s^2]
COMFORT_BOUNDS = {  # name -> (min, max), both strict
    "lon_accel": (MIN_LON_ACCEL, MAX_LON_ACCEL),
    "lat_accel": (-MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
    "jerk": (-MAX_ABS_JERK, MAX_ABS_JERK),
    "lon_jerk": (-MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
    "yaw_rate": (-MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE),
    "yaw_accel": (-MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL),
}
COMFORT_CHECKS = tuple(COMFORT_BOUNDS)

# EC limits on the RMS difference (non-strict)
EC_FEATURES = ("acceleration", "jerk", "yaw_rate", "yaw_accel")
EC_MAX_RMS = (0.7, 0.5, 0.1, 0.1)  # [m/s^2, m/s^3, rad/s, rad/s^2]

# navsim's filter settings
DECIMALS = 8
PRESMOOTH_WINDOW = 8  # EC: acceleration smoothing before its jerk derivative (navsim's default window)
EC_JERK_WINDOW = 15
YAW_WINDOW = 5
MIN_ROWS = YAW_WINDOW  # shortest sequence the filters accept
NAVSIM_PAST_S = 1.5  # navsim's HC past (metric cache: get_ego_past_trajectory(0, 1.5))
COMFORT_RULES = ("metrics_md", "navsim_v1", "navsim_v2")


def comfort_series(states: np.ndarray, dt: float = PDM_DT_S, rules: str = "metrics_md",
                   rear_axle_to_centre: float = 0.0) -> dict[str, np.ndarray]:
    """The six series the C checks bound, name (``COMFORT_CHECKS``) -> (B, T), of states (B, T, STATE_DIM).

    rules (``COMFORT_RULES``, the table in the module docstring): "metrics_md" (the project's),
    "navsim_v1" or "navsim_v2"; rear_axle_to_centre [m] is read by "navsim_v2" only.
    """
    states = _check_states(states, "states")
    _check_rules(rules)
    n_time = states.shape[1]
    ax, ay = states[..., StateIndex.AX], states[..., StateIndex.AY]  # (B, T), rear axle
    heading = _unwrap(states[..., StateIndex.YAW])  # (B, T)
    yaw = {"yaw_rate": _derivative(heading, dt, YAW_WINDOW, order=2, deriv=1),
           "yaw_accel": _derivative(heading, dt, YAW_WINDOW, order=3, deriv=2)}
    if rules == "metrics_md":
        whole = n_time if n_time % 2 else n_time - 1  # whole sequence, odd
        return {"lon_accel": _smooth(ax, whole), "lat_accel": _smooth(ay, whole),
                "jerk": _derivative(_smooth(np.hypot(ax, ay), whole), dt, whole, order=2, deriv=1),
                "lon_jerk": _derivative(_smooth(ax, whole), dt, whole, order=2, deriv=1), **yaw}
    if rules == "navsim_v2":
        ax_c, ay_c = centre_acceleration(states, rear_axle_to_centre, dt)
        accel_window, jerk_window = PRESMOOTH_WINDOW, EC_JERK_WINDOW
    else:  # navsim_v1: rear-axle accelerations over the whole sequence
        ax_c, ay_c = ax, ay
        accel_window = jerk_window = n_time
    return {"lon_accel": _smooth(ax_c, accel_window), "lat_accel": _smooth(ay_c, accel_window),
            "jerk": _derivative(_smooth(np.hypot(ax, ay), PRESMOOTH_WINDOW), dt, jerk_window, order=2, deriv=1),
            "lon_jerk": _derivative(_smooth(ax_c, PRESMOOTH_WINDOW), dt, jerk_window, order=2, deriv=1), **yaw}


def centre_acceleration(states: np.ndarray, rear_axle_to_centre: float, dt: float = PDM_DT_S) -> tuple[np.ndarray, np.ndarray]:
    """(AX, AY) (B, T) each moved from the rear axle to the box centre as navsim v2 moves them.

    navsim's ``get_acceleration_shifted`` adds d * (yaw_rate^2 + yaw_accel) along the displacement
    d = (rear_axle_to_centre, 0), so only AX changes: AX + d (w^2 + w'), AY unchanged. w is the
    YAW_RATE column; w' its backward difference (row 0: 0, as navsim's initial ego state has it).
    """
    rate = states[..., StateIndex.YAW_RATE]
    accel = np.zeros_like(rate)
    accel[:, 1:] = np.diff(rate, axis=-1) / dt
    return states[..., StateIndex.AX] + rear_axle_to_centre * (rate ** 2 + accel), states[..., StateIndex.AY]


def comfort_checks(states: np.ndarray, dt: float = PDM_DT_S, rules: str = "metrics_md",
                   rear_axle_to_centre: float = 0.0) -> np.ndarray:
    """(B, 6) bool: each of the ``COMFORT_CHECKS`` (in that order) holds at every row of states (B, T, STATE_DIM)."""
    series = comfort_series(states, dt, rules, rear_axle_to_centre)
    return np.stack([((lo < series[name]) & (series[name] < hi)).all(axis=-1)
                     for name, (lo, hi) in COMFORT_BOUNDS.items()], axis=-1)


def comfort_ok(states: np.ndarray, dt: float = PDM_DT_S, rules: str = "metrics_md",
               rear_axle_to_centre: float = 0.0) -> np.ndarray:
    """(B,) bool: C, all six comfort checks hold on states (B, T, STATE_DIM)."""
    return comfort_checks(states, dt, rules, rear_axle_to_centre).all(axis=-1)


def history_comfort_ok(past: np.ndarray, states: np.ndarray, dt: float = PDM_DT_S, rules: str = "metrics_md",
                       rear_axle_to_centre: float = 0.0) -> np.ndarray:
    """(B,) bool: HC, the comfort checks on the past (P, 8) followed by each proposal's states (B, T, STATE_DIM).

    past rows are ``PDMEgo.past``: [t_s, x, y, yaw, vx, vy, ax, ay], t_s < 0 ascending at spacing dt
    up to -dt (so that the sequence with states' row 0 at t = 0 is uniformly sampled). P = 0 is C.
    Under the navsim rules only the rows navsim pads with are used (``navsim_history_rows``). The past rows'
    YAW_RATE (read by navsim_v2's centre shift only) is 0: navsim's logged ego states carry no angular velocity
    (``navsim_scenario_utils.ego_status_to_ego_state`` passes none).
    """
    states = _check_states(states, "states")
    _check_rules(rules)
    past = np.asarray(past, dtype=np.float64)
    if past.size == 0:
        return comfort_ok(states, dt, rules, rear_axle_to_centre)
    if past.ndim != 2 or past.shape[1] != 8 or not np.isfinite(past).all():
        raise ValueError(f"past has shape {past.shape} or non-finite values, expected (P, 8) rows "
                         "[t_s, x, y, yaw, vx, vy, ax, ay]")
    times = np.append(past[:, 0], 0.0)
    if not np.allclose(np.diff(times), dt, atol=1e-3):
        raise ValueError(f"past times {past[:, 0].round(3).tolist()} are not spaced by dt={dt} s up to -dt")
    if rules != "metrics_md":
        past = past[navsim_history_rows(past[:, 0])]
    rows = np.zeros((past.shape[0], STATE_DIM), dtype=np.float64)  # columns comfort does not read stay 0
    rows[:, [StateIndex.X, StateIndex.Y, StateIndex.YAW, StateIndex.VX, StateIndex.VY,
             StateIndex.AX, StateIndex.AY]] = past[:, 1:]
    history = np.broadcast_to(rows, (states.shape[0], *rows.shape))  # (B, P, STATE_DIM)
    return comfort_ok(np.concatenate([history, states], axis=1), dt, rules, rear_axle_to_centre)


def navsim_history_rows(times: np.ndarray, dt: float = PDM_DT_S) -> np.ndarray:
    """Indices of the past rows (times t_s < 0, spacing dt) navsim's HC pads the proposal with.

    navsim v2 (``PDMScorer._calculate_history_comfort`` on the metric cache's
    ``get_ego_past_trajectory(0, 1.5)``: the frames at -1.5, -1.0, -0.5 s and the current one, as
    ``sample_past_indices`` gives offsets -3 .. 0) samples that trajectory at ``arange(start, end,
    0.1 s)`` and drops the last sample: -1.5 .. -0.2 s (14 rows). They are then treated as if the
    simulated row 0 followed 0.1 s later (navsim's time axis is ``arange(n) * 0.1``), so the 0.2-s
    gap is part of navsim's rule, reproduced here. A past shorter than 1.5 s starts where it starts.
    """
    start = max(float(times[0]), -NAVSIM_PAST_S)
    grid = np.arange(start, -1e-9, dt)[:-1]  # end = the current frame, t = 0
    return np.flatnonzero(np.isin(np.round(times / dt), np.round(grid / dt)))


def extended_comfort_rms(states: np.ndarray, prev_states: np.ndarray, shift_steps: int = 5,
                         dt: float = PDM_DT_S) -> np.ndarray:
    """(B, 4) RMS over the overlap of the differences of the ``EC_FEATURES`` (module docstring).

    states (B, T, STATE_DIM): this plan; prev_states (B or 1, T, STATE_DIM): the plan made
    shift_steps * dt earlier, simulated from the ego state then (its row k is time
    k * dt - shift_steps * dt; any frame, see the module docstring).
    """
    states = _check_states(states, "states")
    prev_states = _check_states(prev_states, "prev_states")
    n_time = states.shape[1]
    if prev_states.shape[1] != n_time or prev_states.shape[0] not in (1, states.shape[0]):
        raise ValueError(f"prev_states has shape {prev_states.shape}, expected ({states.shape[0]} or 1, {n_time}, "
                         f"{STATE_DIM}) like states {states.shape}")
    if not (isinstance(shift_steps, (int, np.integer)) and 0 < shift_steps <= n_time - MIN_ROWS):
        raise ValueError(f"shift_steps={shift_steps!r}, expected an int in [1, {n_time - MIN_ROWS}] "
                         f"(the overlap needs >= {MIN_ROWS} rows)")
    now = _ec_features(states[:, : n_time - shift_steps], dt)  # (4, B, n)
    before = _ec_features(prev_states[:, shift_steps:], dt)  # (4, B or 1, n)
    return np.sqrt(np.mean((now - before) ** 2, axis=-1)).T  # (B, 4)


def extended_comfort_ok(states: np.ndarray, prev_states: np.ndarray, shift_steps: int = 5,
                        dt: float = PDM_DT_S) -> np.ndarray:
    """(B,) bool: EC, every RMS difference of ``extended_comfort_rms`` <= its ``EC_MAX_RMS`` limit."""
    return (extended_comfort_rms(states, prev_states, shift_steps, dt) <= np.asarray(EC_MAX_RMS)).all(axis=-1)


def _ec_features(states: np.ndarray, dt: float) -> np.ndarray:
    """(4, B, n): acceleration magnitude, its jerk, yaw rate, yaw acceleration of states (B, n, STATE_DIM)."""
    accel = _smooth(np.hypot(states[..., StateIndex.AX], states[..., StateIndex.AY]), PRESMOOTH_WINDOW)
    heading = _unwrap(states[..., StateIndex.YAW])
    return np.stack([accel,
                     _derivative(accel, dt, EC_JERK_WINDOW, order=2, deriv=1),
                     _derivative(heading, dt, YAW_WINDOW, order=2, deriv=1),
                     _derivative(heading, dt, YAW_WINDOW, order=2, deriv=2)])


def _smooth(series: np.ndarray, window: int) -> np.ndarray:
    """Savitzky-Golay smoothing (order 2) along time of (B, T), window capped at T, rounded."""
    return _derivative(series, 1.0, window, order=2, deriv=0)


def _derivative(series: np.ndarray, dt: float, window: int, order: int, deriv: int) -> np.ndarray:
    """Savitzky-Golay derivative of order ``deriv`` along time of (B, T) at spacing dt, window capped at T, rounded."""
    return np.round(series @ _savgol_matrix(series.shape[-1], min(window, series.shape[-1]), order, deriv, dt),
                    DECIMALS)


@lru_cache(maxsize=64)
def _savgol_matrix(n: int, window: int, order: int, deriv: int, delta: float) -> np.ndarray:
    """(n, n) G with ``savgol_filter(x, window, order, deriv, delta, axis=-1) == x @ G`` for x (..., n).

    The filter (``mode="interp"``, SciPy's default and navsim's) is linear in x, so its matrix is
    its response to the identity; applying it is one matmul instead of recomputing the
    coefficients and edge fits per call (same values up to float rounding, ~1e-15).
    """
    gain = savgol_filter(np.eye(n), window, order, deriv=deriv, delta=delta, axis=-1)
    gain.setflags(write=False)
    return gain


def _unwrap(heading: np.ndarray) -> np.ndarray:
    """Headings (B, T) made continuous: each step is reduced by the multiple of 2 pi nearest to it (navsim's rule)."""
    turns = np.zeros_like(heading)
    turns[:, 1:] = np.cumsum(np.round(np.diff(heading, axis=-1) / (2.0 * math.pi)), axis=-1)
    return heading - 2.0 * math.pi * turns


def _check_rules(rules: str) -> None:
    if rules not in COMFORT_RULES:
        raise ValueError(f"comfort rules {rules!r}, expected one of {COMFORT_RULES}")


def _check_states(states: np.ndarray, name: str) -> np.ndarray:
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 3 or states.shape[2] != STATE_DIM or states.shape[1] < MIN_ROWS:
        raise ValueError(f"{name} has shape {states.shape}, expected (B, T >= {MIN_ROWS}, {STATE_DIM})")
    if not np.isfinite(states[..., [StateIndex.AX, StateIndex.AY, StateIndex.YAW]]).all():
        raise ValueError(f"{name} has non-finite AX, AY or YAW values")
    return states
