"""Plan interpolation and closed-loop tracking: a kinematic bicycle model under nuPlan's LQR tracker.

NAVSIM does not score the 8 planned poses directly (docs/metrics.md §3). It interpolates them to
the 0.1 s grid, then *drives* them: a simulated ego (kinematic bicycle model, rear-axle reference
point) follows the interpolated poses under nuPlan's LQR tracker, and the scorer reads the
simulated states. This module re-implements that pipeline, batched over B proposals with numpy
(a Python loop over the time steps only).

Frames, units, time (as in ``scene.py``): the ego rear-axle frame at the scene's keyframe t,
x forward, y left, metres, radians, seconds; row k of every time axis is t + k * dt with
dt = ``PDM_DT_S`` = 0.1 s, k = 0 .. 40 (41 states, row 0 = now).

State columns (``StateIndex``, ``STATE_DIM`` = 9), each row k of ``track``'s output::

    X, Y, YAW       rear-axle pose; YAW is continuous (never wrapped to (-pi, pi])
    VX              longitudinal speed [m/s] (signed; < 0 would mean reversing)
    VY              lateral speed, always 0: the rear axle of a kinematic bicycle does not slip
    AX              longitudinal acceleration [m/s^2] applied over step k-1 -> k (row 0: measured)
    AY              lateral acceleration [m/s^2], v * yaw_rate (see ``TrackerConfig.lateral_accel``)
    YAW_RATE        v * tan(STEER) / L [rad/s]
    STEER           front-wheel steering angle [rad]

and these identities hold exactly (forward Euler, as nuPlan / navsim integrate)::

    X[k+1]   = X[k] + dt * VX[k] * cos(YAW[k])        Y[k+1] = Y[k] + dt * VX[k] * sin(YAW[k])
    YAW[k+1] = YAW[k] + dt * YAW_RATE[k]              VX[k+1] = VX[k] + dt * AX[k+1]
    YAW_RATE[k] = VX[k] * tan(STEER[k]) / L           AY[k] = VX[k] * YAW_RATE[k]  (lateral_accel="centripetal")

Pipeline (every step batched over proposals):

1. ``interpolate_plan``: the 8 poses at 0.5 s .. 4 s with the current pose (0, 0, 0) prepended,
   linearly interpolated to 0.1 s (x, y linear; heading linear after ``np.unwrap``).
2. Reference profiles (nuPlan's ``get_velocity_curvature_profiles_with_derivatives_from_poses``):
   a speed profile v_k and a curvature profile kappa_k, k = 0 .. T-2, fitted to the T reference
   poses by two regularised least-squares problems. Speed: the displacement of step k is modelled
   as dt * v_k * (cos h_k, sin h_k) with v_k = v_0 + dt * sum_{m<k} a_m, and the unknowns
   (v_0, a_0 .. a_{T-3}) minimise the squared displacement residual + ``jerk_penalty`` * sum of
   squared acceleration differences. Because (cos h, sin h) is a unit vector the normal matrix does
   not depend on the headings, so the whole fit is one fixed (T-1, T-1) matrix applied to the
   displacements projected on the reference heading (derived here; computed once and cached).
   Curvature: the heading change of step k is modelled as dt * v_k * kappa_k with
   kappa_k = kappa_0 + dt * sum_{m<k} r_m, penalising ``curvature_rate_penalty`` * r^2 and
   ``initial_curvature_penalty`` * kappa_0^2 (which keeps a standing proposal well posed).
   Written in the curvatures themselves (r_m = (kappa_{m+1} - kappa_m) / dt) the normal matrix
   is tridiagonal, solved by batched elimination (``reference_profiles``).
3. Closed loop, for k = 0 .. T-2: the controller (below) turns the simulated state at k and the
   reference into an acceleration and a steering-rate command; the model (below) propagates to k+1.

Controller (nuPlan's ``LQRTracker`` / navsim's ``BatchLQRTracker``), horizon N = 10 steps of dt:

- The commands are held constant over the N-step horizon and chosen to minimise one quadratic
  cost of the state N steps ahead plus the input ("one-step LQR" over the lumped horizon; nuPlan
  does not run a Riccati recursion). With one scalar input per subsystem the minimiser is closed
  form: u = -(b^T Q e) / (b^T Q b + R), e = the predicted state at N under u = 0, b = its
  sensitivity to u.
- Longitudinal: state v, input a, v_N = v + N dt a; target = the fitted speed at min(k + N, T-2).
  Q = ``q_longitudinal`` = 10, R = ``r_longitudinal`` = 1.
- Lateral: state (lateral error, heading error, steering angle) measured in the frame of the
  reference pose at the same time index k (the tracker is time-indexed, not nearest-point);
  dynamics linearised about the speeds v + j dt a (j = 0 .. N-1, a = the longitudinal command) and
  the fitted curvatures kappa_{min(k+j, T-2)}:
  e' = e + dt v_j psi,  psi' = psi + dt v_j (delta / L - kappa_j),  delta' = delta + dt u.
  The N-step composition is written out in closed form (prefix sums, ``_lateral_command``) rather
  than as N products of 3x3 matrices; heading and steering components of e are wrapped to
  (-pi, pi] as nuPlan does. Q = diag(``q_lateral``) = diag(1, 10, 0), R = ``r_lateral`` = 1.
- Stopping: when both the current speed and the target speed are <= ``stopping_speed`` (0.2 m/s)
  the LQR is replaced by a = -``stopping_gain`` (v - v_target) (gain 0.5) and zero steering rate.

Model (navsim's ``BatchKinematicBicycleModel``), from state k to k+1:

- First-order lags on the commands (navsim's low-pass filters): applied acceleration
  a = AX[k] + dt / (dt + tau_a) (a_cmd - AX[k]) with tau_a = ``accel_time_constant`` = 0.2 s;
  applied steering rate = dt / (dt + tau_s) * rate_cmd with tau_s = ``steering_time_constant``
  = 0.05 s.
- Limits: steering angle clipped to +-``max_steering_angle`` = pi / 3 (navsim's value; nuPlan's
  LQR example uses the same). navsim applies no acceleration or steering-rate limit; the
  ``min_acceleration`` / ``max_acceleration`` / ``max_steering_rate`` fields exist so that actuator
  limits can be studied, and default to +-inf (i.e. navsim's behaviour). Any limit is applied to
  the lagged command, so the stored rows still satisfy the identities above.
- Forward Euler with the state at k (position, heading, speed), then YAW_RATE, AY from the new
  speed and steering angle.

Initial state (row 0): x = y = yaw = 0; VX = ``ego.velocity[0]``, the longitudinal rear-axle speed
(the kinematic bicycle has no lateral speed, so ``ego.velocity[1]`` is dropped rather than folded
into a norm: the norm would overstate forward speed whenever the logged rear axle slides); AX =
``ego.acceleration[0]``; STEER = atan(L * yaw_rate / VX), clipped, or 0 when |VX| is below
``steer_init_min_speed`` (the angle is unobservable at standstill).

Deliberate differences from navsim, all named:

- Initial steering from the logged yaw rate (navsim takes the ego state's tire steering angle,
  which nuPlan's database-built ego states set to 0, so navsim's first step drives straight;
  ``initial_steering="zero"`` reproduces that).
- AY = v * yaw_rate (``lateral_accel="centripetal"``). navsim's model writes AY = 0 for every
  simulated row (row 0 keeps the measured lateral acceleration), so its v1 lateral-acceleration
  check and the lateral part of |jerk| only ever see row 0; ``lateral_accel="navsim"`` reproduces
  that.
- YAW is not wrapped each step (navsim wraps to the principal value; the comfort checks unwrap).
- The two regularised least-squares fits are solved as described in step 2 (navsim: ``pinv`` of
  the normal matrices in its unknowns). Both problems are strictly convex, so the minimiser is
  the same; the test suite checks it against nuPlan's formulation.
- Wheelbase: the ego's vehicle's (``PDMEgo.vehicle``, tpsdrive/vehicle.py): the nuScenes car's
  2.588 m for this project's scenes, nuPlan's Pacifica's 3.089 m for NAVSIM's.

References: Dauner et al., "NAVSIM: Data-Driven Non-Reactive Autonomous Vehicle Simulation and
Benchmarking", NeurIPS 2024 Datasets & Benchmarks (github.com/autonomousvision/navsim,
``navsim/planning/simulation/planner/pdm_planner/simulation/``: ``pdm_simulator.py``,
``batch_lqr.py``, ``batch_lqr_utils.py``, ``batch_kinematic_bicycle.py``); nuPlan devkit
(github.com/motional/nuplan-devkit, ``nuplan/planning/simulation/controller/tracker/lqr.py``).
Facts were read there; the code here is written from the equations above.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from tpsdrive.eval.pdm.scene import PDM_DT_S, PDM_STEPS, PLAN_DT_S, PLAN_POSES, PDMEgo


class StateIndex:
    """Column of each quantity in a state row (see the module docstring for units and identities)."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4
    AX = 5
    AY = 6
    YAW_RATE = 7
    STEER = 8


STATE_DIM = 9
LATERAL_ACCEL_MODES = ("centripetal", "navsim")
INITIAL_STEERING_MODES = ("yaw_rate", "zero")


@dataclass(frozen=True)
class TrackerConfig:
    """LQR weights, reference-fit penalties and model limits. Defaults are navsim's / nuPlan's values."""

    # longitudinal LQR: cost q * (v_N - v_target)^2 + r * a^2
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    # lateral LQR: cost e_N^T diag(q_lateral) e_N + r * steering_rate^2, e = (lateral, heading, steering)
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    tracking_horizon: int = 10  # steps of dt the commands are held for in the LQR prediction
    # reference-profile fit (nuPlan's defaults)
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    # stopping P controller
    stopping_gain: float = 0.5  # [1/s]
    stopping_speed: float = 0.2  # [m/s]
    # motion model
    accel_time_constant: float = 0.2  # [s] first-order lag on the acceleration command
    steering_time_constant: float = 0.05  # [s] first-order lag on the steering angle
    max_steering_angle: float = math.pi / 3  # [rad] navsim's BatchKinematicBicycleModel
    max_steering_rate: float = math.inf  # [rad/s] navsim: none
    min_acceleration: float = -math.inf  # [m/s^2] navsim: none
    max_acceleration: float = math.inf  # [m/s^2] navsim: none
    steer_init_min_speed: float = 0.2  # [m/s] below this the initial steering angle is 0
    wheelbase: float | None = None  # [m]; None: the ego's vehicle's (PDMEgo.vehicle)
    lateral_accel: str = "centripetal"  # AY = v * yaw_rate; "navsim": AY = 0 after row 0
    initial_steering: str = "yaw_rate"  # atan(L * yaw_rate / v); "zero": navsim's (its ego states' tire angle is 0)

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> None:
            raise ValueError(f"TrackerConfig.{name}={getattr(self, name)!r}, expected {expected}")

        for name in ("q_longitudinal", "stopping_speed", "accel_time_constant", "steering_time_constant",
                     "steer_init_min_speed"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                bad(name, "a finite number >= 0")
        for name in ("r_longitudinal", "r_lateral", "jerk_penalty", "curvature_rate_penalty",
                     "initial_curvature_penalty", "stopping_gain") + (("wheelbase",) if self.wheelbase is not None else ()):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                bad(name, "a finite number > 0")
        if len(self.q_lateral) != 3 or not all(math.isfinite(q) and q >= 0 for q in self.q_lateral):
            bad("q_lateral", "3 finite weights >= 0 (lateral error, heading error, steering angle)")
        if not isinstance(self.tracking_horizon, int) or self.tracking_horizon < 2:
            bad("tracking_horizon", "an int >= 2 (with 1 step the steering rate cannot move the heading)")
        if not 0 < self.max_steering_angle < math.pi / 2:
            bad("max_steering_angle", "in (0, pi/2) rad")
        if not self.max_steering_rate > 0:
            bad("max_steering_rate", "> 0 rad/s (math.inf for no limit)")
        if not self.min_acceleration < 0 < self.max_acceleration:
            bad("min_acceleration" if self.min_acceleration >= 0 else "max_acceleration",
                "min_acceleration < 0 < max_acceleration (+-math.inf for no limit)")
        if self.lateral_accel not in LATERAL_ACCEL_MODES:
            bad("lateral_accel", f"one of {LATERAL_ACCEL_MODES}")
        if self.initial_steering not in INITIAL_STEERING_MODES:
            bad("initial_steering", f"one of {INITIAL_STEERING_MODES}")


def interpolate_plan(plans: np.ndarray) -> np.ndarray:
    """(B, 8, 3) poses (x, y, heading) at 0.5 s .. 4 s -> (B, 41, 3) poses at 0.1 s, row 0 = (0, 0, 0).

    x, y are linear between knots; the heading is linear after ``np.unwrap`` over the 9 knots (the
    current heading 0 included), so a plan that crosses +-pi turns the short way and the output
    heading is continuous (it equals the input modulo 2 pi at the knots, and exactly when the input
    is already continuous from 0). Rows 5, 10, .., 40 are the input poses bit for bit.
    """
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim != 3 or plans.shape[1:] != (PLAN_POSES, 3):
        raise ValueError(f"plans have shape {plans.shape}, expected (B, {PLAN_POSES}, 3) poses x, y, heading")
    if not np.isfinite(plans).all():
        raise ValueError("plans have non-finite values")
    sub = round(PLAN_DT_S / PDM_DT_S)  # 5 fine steps per plan step
    knots = np.concatenate([np.zeros_like(plans[:, :1]), plans], axis=1)  # (B, 9, 3)
    knots[..., 2] = np.unwrap(knots[..., 2], axis=1)
    knots = np.concatenate([knots, knots[:, -1:]], axis=1)  # (B, 10, 3): the last knot gets a right neighbour
    k = np.arange(PDM_STEPS + 1)
    seg, frac = k // sub, (k % sub) / sub  # (41,): knot to the left, fraction towards the next
    lo, hi = knots[:, seg], knots[:, seg + 1]  # (B, 41, 3)
    return lo + frac[None, :, None] * (hi - lo)  # frac = 0 at knots: exactly lo


def simulate_plans(plans: np.ndarray, ego: PDMEgo, dt: float = PDM_DT_S,
                   config: TrackerConfig | None = None) -> np.ndarray:
    """(B, 8, 3) plans -> (B, 41, STATE_DIM) simulated states: ``track(interpolate_plan(plans), ego)``."""
    return track(interpolate_plan(plans), ego, dt=dt, config=config)


def track(reference: np.ndarray, ego: PDMEgo, dt: float = PDM_DT_S,
          config: TrackerConfig | None = None) -> np.ndarray:
    """Drive reference poses (B, T, 3) at spacing dt with the LQR-controlled bicycle -> states (B, T, STATE_DIM).

    T is 41 for a NAVSIM plan (any T >= 4 works); row 0 of the reference is the current pose, and
    row 0 of the output is the initial state built from ``ego`` (module docstring).
    """
    cfg = _for_vehicle(config if config is not None else TrackerConfig(), ego)
    ref = np.asarray(reference, dtype=np.float64)
    if ref.ndim != 3 or ref.shape[2] != 3 or ref.shape[1] < 4:
        raise ValueError(f"reference has shape {ref.shape}, expected (B, T >= 4, 3) poses x, y, heading")
    if not np.isfinite(ref).all():
        raise ValueError("reference has non-finite values")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt!r}, expected a finite time step > 0 s")
    n_batch, n_time, _ = ref.shape

    speed, curvature = reference_profiles(ref, dt, cfg)  # (B, T-1) each
    steps = np.arange(n_time - 1)
    speed_target = speed[:, np.minimum(steps + cfg.tracking_horizon, n_time - 2)]  # (B, T-1): LQR target N ahead
    # time-major, batch-last copies: inside the loop every quantity is a contiguous (B,) row
    moments = np.ascontiguousarray(_curvature_moments(curvature, cfg.tracking_horizon).transpose(2, 0, 1))  # (T-1, 6, B)
    frame = np.stack([ref[..., 0], ref[..., 1], ref[..., 2], np.sin(ref[..., 2]), np.cos(ref[..., 2])])  # (5, B, T)
    frame = np.ascontiguousarray(frame.transpose(2, 0, 1))  # (T, 5, B): x, y, heading, sin, cos of the reference
    speed_target = np.ascontiguousarray(speed_target.T)  # (T-1, B)

    sim = np.empty((n_time, STATE_DIM, n_batch), dtype=np.float64)  # sim[k]: the state at k, (STATE_DIM, B)
    sim[0] = initial_state(ego, cfg)[:, None]
    for k in range(n_time - 1):
        accel_cmd, steer_rate_cmd = _commands(sim[k], frame[k], speed_target[k], moments[k], dt, cfg)
        _propagate(sim[k], accel_cmd, steer_rate_cmd, dt, cfg, out=sim[k + 1])
    return np.ascontiguousarray(sim.transpose(2, 0, 1))  # (B, T, STATE_DIM)


def _for_vehicle(cfg: TrackerConfig, ego: PDMEgo) -> TrackerConfig:
    """The config with its wheelbase: the one it names, else the ego's vehicle's."""
    return cfg if cfg.wheelbase is not None else dataclasses.replace(cfg, wheelbase=ego.vehicle.wheelbase)


def initial_state(ego: PDMEgo, config: TrackerConfig | None = None) -> np.ndarray:
    """(STATE_DIM,) row 0 of every simulation: pose 0, the ego's speed / acceleration, steering from yaw rate."""
    cfg = _for_vehicle(config if config is not None else TrackerConfig(), ego)
    speed = float(ego.velocity[0])
    accel = min(max(float(ego.acceleration[0]), cfg.min_acceleration), cfg.max_acceleration)
    if cfg.initial_steering == "yaw_rate" and abs(speed) >= cfg.steer_init_min_speed and speed != 0.0:
        steer = math.atan(cfg.wheelbase * float(ego.yaw_rate) / speed)
    else:
        steer = 0.0
    steer = min(max(steer, -cfg.max_steering_angle), cfg.max_steering_angle)
    row = np.zeros(STATE_DIM, dtype=np.float64)
    row[StateIndex.VX] = speed
    row[StateIndex.AX] = accel
    row[StateIndex.STEER] = steer
    row[StateIndex.YAW_RATE] = speed * math.tan(steer) / cfg.wheelbase
    row[StateIndex.AY] = (speed * row[StateIndex.YAW_RATE] if cfg.lateral_accel == "centripetal"
                          else float(ego.acceleration[1]))
    return row


def reference_profiles(reference: np.ndarray, dt: float, config: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Fitted speed [m/s] and curvature [1/m] profiles (B, T-1) each of reference poses (B, T, 3).

    Entry k describes step k -> k+1 (module docstring, step 2). The curvature problem is solved in
    the curvatures themselves rather than in nuPlan's unknowns (kappa_0, rates): with
    r_m = (kappa_{m+1} - kappa_m) / dt the same cost reads
        sum_k (dt v_k kappa_k - dh_k)^2 + initial_penalty kappa_0^2
            + (rate_penalty / dt^2) sum_m (kappa_{m+1} - kappa_m)^2,
    whose normal matrix is tridiagonal (same minimiser, solved by batched elimination).
    """
    n_steps = reference.shape[1] - 1
    delta = np.diff(reference, axis=1)  # (B, T-1, 3)
    heading = reference[:, :-1, 2]  # (B, T-1): heading at the start of each step
    along = np.cos(heading) * delta[..., 0] + np.sin(heading) * delta[..., 1]  # (B, T-1) displacement along heading
    speed = along @ _speed_fit_matrix(n_steps, dt, config.jerk_penalty).T  # (B, T-1)

    smooth = config.curvature_rate_penalty / dt**2
    degree = np.full(n_steps, 2.0)
    degree[[0, -1]] = 1.0  # ends of the difference chain
    diag = (dt * speed) ** 2 + smooth * degree  # (B, T-1)
    diag[:, 0] += config.initial_curvature_penalty
    rhs = dt * speed * _wrap(delta[..., 2])  # (B, T-1)
    curvature = _solve_tridiagonal(diag, -smooth, rhs)
    return speed, curvature


def _solve_tridiagonal(diag: np.ndarray, off: float, rhs: np.ndarray) -> np.ndarray:
    """Solve (B, n) symmetric positive definite tridiagonal systems with constant off-diagonal ``off``.

    Elimination without pivoting (stable for SPD matrices), batched over rows; loops over n.
    """
    n = diag.shape[1]
    ratio = np.empty_like(diag)  # off / pivot
    reduced = np.empty_like(rhs)
    pivot = diag[:, 0]
    ratio[:, 0], reduced[:, 0] = off / pivot, rhs[:, 0] / pivot
    for i in range(1, n):
        pivot = diag[:, i] - off * ratio[:, i - 1]
        ratio[:, i] = off / pivot
        reduced[:, i] = (rhs[:, i] - off * reduced[:, i - 1]) / pivot
    out = np.empty_like(rhs)
    out[:, -1] = reduced[:, -1]
    for i in range(n - 2, -1, -1):
        out[:, i] = reduced[:, i] - ratio[:, i] * out[:, i + 1]
    return out


@lru_cache(maxsize=8)
def _speed_fit_matrix(n: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """(n, n) W with fitted speeds = W @ (displacements along the heading), n = T-1 steps.

    Unknowns theta = (v_0, a_0 .. a_{n-2}); speeds v = S theta with S the integration matrix
    (v_k = v_0 + dt sum_{m<k} a_m); the displacement model dt v_k u_k has |u_k| = 1, so the normal
    matrix is dt^2 S^T S + jerk_penalty D^T D (D: differences of consecutive accelerations) and the
    right-hand side dt S^T (displacement . u): nothing depends on the proposal.
    """
    integ = np.tril(np.full((n, n), dt))
    integ[:, 0] = 1.0
    diff = np.zeros((n - 2, n))
    rows = np.arange(n - 2)
    diff[rows, rows + 1], diff[rows, rows + 2] = -1.0, 1.0  # a_{m+1} - a_m, with a_m = theta_{m+1}
    normal = dt**2 * integ.T @ integ + jerk_penalty * diff.T @ diff
    fit = integ @ np.linalg.solve(normal, dt * integ.T)
    fit.setflags(write=False)
    return fit


@lru_cache(maxsize=8)
def _horizon_sums(n: int) -> tuple[float, ...]:
    """Sums over the horizon j = 0 .. n-1 used by ``_lateral_command``.

    With T2_j = sum_{m<j} m and T3_j = sum_{m<j} m^2: (sum j, sum j^2, sum T2, sum j T2, sum T3, sum j T3).
    """
    j = np.arange(n, dtype=np.float64)
    t2 = np.cumsum(j) - j
    t3 = np.cumsum(j**2) - j**2
    return tuple(float(x) for x in (j.sum(), (j**2).sum(), t2.sum(), (j * t2).sum(), t3.sum(), (j * t3).sum()))


def _curvature_moments(curvature: np.ndarray, n_horizon: int) -> np.ndarray:
    """(6, B, T-1) weighted sums of the curvatures over the horizon ahead of each step k.

    kappa_j = curvature[min(k + j, T-2)] (the last fitted value repeats past the end, as nuPlan
    pads), K0_j = sum_{m<j} kappa_m, K1_j = sum_{m<j} m kappa_m; rows:
    (sum kappa_j, sum j kappa_j, sum K0_j, sum K1_j, sum j K0_j, sum j K1_j).
    """
    n_steps = curvature.shape[1]
    j = np.arange(n_horizon, dtype=np.float64)
    ahead = curvature[:, np.minimum(np.arange(n_steps)[:, None] + np.arange(n_horizon), n_steps - 1)]  # (B, T-1, N)
    weighted = j * ahead
    prefix0 = np.cumsum(ahead, axis=-1) - ahead
    prefix1 = np.cumsum(weighted, axis=-1) - weighted
    return np.stack([ahead.sum(-1), weighted.sum(-1), prefix0.sum(-1), prefix1.sum(-1),
                     (j * prefix0).sum(-1), (j * prefix1).sum(-1)])


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles to (-pi, pi]."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def _commands(state: np.ndarray, ref_frame: np.ndarray, speed_target: np.ndarray, moments: np.ndarray,
              dt: float, cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering-rate commands (B,) each from the state (STATE_DIM, B) at step k.

    ref_frame (5, B): x, y, heading, sin(heading), cos(heading) of the reference pose at the same
    time index; speed_target (B,): the fitted speed N steps ahead; moments (6, B):
    ``_curvature_moments`` at k.
    """
    speed = state[StateIndex.VX]
    lever = cfg.tracking_horizon * dt  # v_N = v + lever * a
    accel = -cfg.q_longitudinal * lever * (speed - speed_target) / (cfg.q_longitudinal * lever**2 + cfg.r_longitudinal)
    steer_rate = _lateral_command(state, ref_frame, accel, moments, dt, cfg)

    stop = (speed_target <= cfg.stopping_speed) & (speed <= cfg.stopping_speed)
    if stop.any():
        accel = np.where(stop, -cfg.stopping_gain * (speed - speed_target), accel)
        steer_rate = np.where(stop, 0.0, steer_rate)
    return accel, steer_rate


def _lateral_command(state: np.ndarray, ref_frame: np.ndarray, accel: np.ndarray, moments: np.ndarray,
                     dt: float, cfg: TrackerConfig) -> np.ndarray:
    """Steering-rate command (B,) of the lateral one-step LQR over the N-step horizon, in closed form.

    Per step j = 0 .. N-1 of the horizon, linearised about v_j = v + j dt a: l_j = dt v_j = alpha + beta j
    (alpha = dt v, beta = dt^2 a), h_j = l_j / L, c_j = l_j kappa_j. With the input u held, the recursion
        e' = e + l_j psi,   psi' = psi + h_j delta - c_j,   delta' = delta + dt u
    gives delta_j = delta_0 + j dt u and, with exclusive prefix sums H_j = sum_{m<j} h_m,
    M_j = sum_{m<j} m h_m, C_j = sum_{m<j} c_m,
        psi_N = psi_0 + delta_0 sum h_j + dt u sum j h_j - sum c_j
        e_N   = e_0 + psi_0 sum l_j + delta_0 sum l_j H_j + dt u sum l_j M_j - sum l_j C_j.
    Every sum is a polynomial in (alpha, beta) with coefficients from ``_horizon_sums`` (j only) and
    ``_curvature_moments`` (j and kappa), so no array over the horizon is built per step. The test
    suite checks this against the explicit product of the N per-step 3x3 matrices (nuPlan's form).
    """
    ref_x, ref_y, ref_heading, ref_sin, ref_cos = ref_frame
    lateral = ((state[StateIndex.Y] - ref_y) * ref_cos
               - (state[StateIndex.X] - ref_x) * ref_sin)  # (B,) left of the reference is positive
    heading = _wrap(state[StateIndex.YAW] - ref_heading)
    steer = state[StateIndex.STEER]  # |steer| <= max_steering_angle < pi/2: wrapping it is the identity

    n = cfg.tracking_horizon
    s_j, s_jj, s_t2, s_jt2, s_t3, s_jt3 = _horizon_sums(n)
    k0, k1, m00, m01, m10, m11 = moments
    inv_l = 1.0 / cfg.wheelbase
    alpha = dt * state[StateIndex.VX]
    beta = dt * dt * accel
    aa, ab, bb = alpha * alpha, alpha * beta, beta * beta
    sum_l = alpha * n + beta * s_j
    sum_l_h = (aa * s_j + ab * (s_t2 + s_jj) + bb * s_jt2) * inv_l
    sum_l_m = (aa * s_t2 + ab * (s_t3 + s_jt2) + bb * s_jt3) * inv_l
    sum_l_c = aa * m00 + ab * (m01 + m10) + bb * m11
    sum_jh = (alpha * s_j + beta * s_jj) * inv_l
    sum_c = alpha * k0 + beta * k1

    lat_free = lateral + heading * sum_l + steer * sum_l_h - sum_l_c  # state at N under u = 0
    head_free = _wrap(heading + steer * sum_l * inv_l - sum_c)
    b_lat, b_head, b_steer = dt * sum_l_m, dt * sum_jh, n * dt  # d(state at N) / du
    q_lat, q_head, q_steer = cfg.q_lateral
    num = q_lat * b_lat * lat_free + q_head * b_head * head_free + q_steer * b_steer * steer
    den = q_lat * b_lat * b_lat + q_head * b_head * b_head + q_steer * b_steer * b_steer + cfg.r_lateral
    return -num / den


def _propagate(state: np.ndarray, accel_cmd: np.ndarray, steer_rate_cmd: np.ndarray, dt: float,
               cfg: TrackerConfig, out: np.ndarray) -> None:
    """Write the state at k+1 into ``out`` (STATE_DIM, B) from the state at k: lags, limits, forward Euler."""
    accel_prev, steer = state[StateIndex.AX], state[StateIndex.STEER]
    accel = accel_prev + dt / (dt + cfg.accel_time_constant) * (accel_cmd - accel_prev)
    if math.isfinite(cfg.min_acceleration) or math.isfinite(cfg.max_acceleration):
        accel = np.minimum(np.maximum(accel, cfg.min_acceleration), cfg.max_acceleration)
    steer_rate = dt / (dt + cfg.steering_time_constant) * steer_rate_cmd
    if math.isfinite(cfg.max_steering_rate):
        steer_rate = np.minimum(np.maximum(steer_rate, -cfg.max_steering_rate), cfg.max_steering_rate)
    new_steer = np.minimum(np.maximum(steer + dt * steer_rate, -cfg.max_steering_angle), cfg.max_steering_angle)

    speed, yaw = state[StateIndex.VX], state[StateIndex.YAW]
    new_speed = speed + dt * accel
    out[StateIndex.X] = state[StateIndex.X] + dt * speed * np.cos(yaw)
    out[StateIndex.Y] = state[StateIndex.Y] + dt * speed * np.sin(yaw)
    out[StateIndex.YAW] = yaw + dt * state[StateIndex.YAW_RATE]
    out[StateIndex.VX] = new_speed
    out[StateIndex.VY] = 0.0
    out[StateIndex.AX] = accel
    out[StateIndex.STEER] = new_steer
    out[StateIndex.YAW_RATE] = new_speed * np.tan(new_steer) * (1.0 / cfg.wheelbase)
    out[StateIndex.AY] = out[StateIndex.YAW_RATE] * new_speed if cfg.lateral_accel == "centripetal" else 0.0
