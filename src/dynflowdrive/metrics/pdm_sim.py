"""The ego in the NavSim v1.1 PDM score: how a planned trajectory becomes simulated states, and its box.

The planner's poses are interpolated to 10 Hz, tracked by NavSim's batch LQR controller and driven
through a kinematic bicycle model (docs/metrics.md "Closed loop"); the scorer reads the
simulated states, never the waypoints. The ego's footprint and the box tests the scorer needs close the
module. Every function is vectorised over N trajectories of one scene.

Dimensions: N trajectories, T = 41 states at t = 0, 0.1, ..., 4.0 s. Poses are rear-axle (x, y, yaw) in
the world frame (metres, radians) unless a name says ``local`` (the ego frame at t = 0: x forward,
y left). A state row is (x, y, yaw, v, a_x, a_y, steering angle), indexed by the constants below.
"""

from __future__ import annotations

import functools
import typing
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dynflowdrive.geometry.planar import oriented_box_corners

VelocityRegulariser = Literal["navsim", "jerk"]
VELOCITY_REGULARISERS: tuple[VelocityRegulariser, ...] = typing.get_args(VelocityRegulariser)

DT = 0.1  # seconds between simulated states
NUM_STATES = 41  # 0..4 s at 10 Hz
WAYPOINT_INTERVAL = 0.5  # seconds between the planner's poses
NUM_WAYPOINTS = 8

# Kinematic bicycle (nuPlan's Pacifica, navsim_pdms.md section 1.4 and 2)
WHEELBASE = 3.089
MAX_STEERING = np.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05

# Batch LQR tracker (navsim_pdms.md section 1.3)
TRACKING_HORIZON = 10  # steps of DT
Q_LONGITUDINAL, R_LONGITUDINAL = 10.0, 1.0
Q_LATERAL = (1.0, 10.0, 0.0)  # lateral error, heading error, steering angle
R_LATERAL = 1.0
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_VELOCITY = 0.2  # m/s, below which (reference and current) the stopping controller acts
STOPPING_GAIN = 0.5

# Footprint (nuPlan Pacifica, section 2)
EGO_LENGTH, EGO_WIDTH = 5.176, 2.297
EGO_REAR_AXLE_TO_CENTRE = 1.461
EGO_FRONT = EGO_REAR_AXLE_TO_CENTRE + EGO_LENGTH / 2  # rear axle to front bumper, 4.049 m


@dataclass(frozen=True)
class EgoShape:
    """The ego's box: length and width, and how far its centre lies ahead of the rear axle (metres).

    NavSim scores with its data's vehicle (``NAVSIM_EGO``); a scene of another vehicle carries its own,
    so that NC, DAC and TTC test the car that was actually driven. The bicycle model's constants stay
    NavSim's either way.
    """

    length: float
    width: float
    rear_axle_to_centre: float

    @property
    def front(self) -> float:
        """Rear axle to front bumper."""
        return self.rear_axle_to_centre + self.length / 2

    @property
    def radius(self) -> float:
        """Half the box diagonal."""
        return float(np.hypot(self.length, self.width)) / 2


NAVSIM_EGO = EgoShape(EGO_LENGTH, EGO_WIDTH, EGO_REAR_AXLE_TO_CENTRE)

X, Y, YAW, V, AX, AY, STEER = range(7)
STATE_SIZE = 7


def wrap(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def interpolate_waypoints(waypoints: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Prepend the current pose to the 8 waypoints and sample them linearly at 10 Hz (heading unwrapped).

    Args:
        waypoints: (N, 8, 3) world poses at t = 0.5, 1.0, ..., 4.0 s.
        start: (3,) world pose at t = 0.
    Returns:
        (N, 41, 3) world poses at t = 0, 0.1, ..., 4.0 s.
    """
    n = len(waypoints)
    poses = np.concatenate([np.broadcast_to(start, (n, 1, 3)), waypoints], axis=1)  # (N, 9, 3), a copy
    poses[..., 2] = np.unwrap(poses[..., 2], axis=1)
    per_interval = int(round(WAYPOINT_INTERVAL / DT))
    k = np.arange(NUM_STATES)
    left = np.minimum(k // per_interval, NUM_WAYPOINTS - 1)
    fraction = ((k - left * per_interval) / per_interval)[None, :, None]
    return poses[:, left] * (1.0 - fraction) + poses[:, left + 1] * fraction


def rows_times(x: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(N, J): x (N, K) times matrix (J, K) transposed, one (1, K) x (K, J) product per row.

    A single (N, K) x (K, J) product may add in an order that depends on N; a trajectory's numbers must
    not depend on how many trajectories are scored with it (tests/test_pdm.py checks this).
    """
    return np.matmul(np.ascontiguousarray(x)[:, None, :], np.ascontiguousarray(matrix.T))[:, 0]


def acceleration_regulariser(accelerations: int, kind: VelocityRegulariser = "navsim") -> np.ndarray:
    """(A - 1, A) the matrix R whose squared norm ||R a||^2 the velocity fit penalises, for A accelerations.

    ``jerk``: the successive differences a_{j+1} - a_j, the penalty the fit is described with.
    ``navsim``: what NavSim's ``_make_banded_difference_matrix`` builds (every version to date): it writes
    the +1 band and then the -1 band over it, so R is -I with one +1 in its last corner, and the fit
    penalises the accelerations themselves, a_0^2 + ... + a_{A-3}^2, plus the last difference
    (a_{A-1} - a_{A-2})^2. Published PDM scores were computed with this one.
    """
    if kind == "jerk":
        return np.diff(np.eye(accelerations), axis=0)
    if kind == "navsim":
        banded = np.zeros((accelerations - 1, accelerations))
        banded[:, :-1] = -np.eye(accelerations - 1)
        banded[-1, -1] = 1.0
        return banded
    raise ValueError(f"velocity regulariser must be one of {', '.join(VELOCITY_REGULARISERS)}, got {kind!r}")


@functools.cache
def _velocity_fit(steps: int, kind: VelocityRegulariser = "navsim") -> np.ndarray:
    """(steps, steps) the matrix taking the along-heading displacements to the fitted speeds.

    The unknowns are the initial speed and steps - 1 accelerations, v_k = v_0 + DT * sum_{j<k} a_j; the
    model is displacement_k = v_k * DT * (cos yaw_k, sin yaw_k) and the penalty JERK_PENALTY * ||R a||^2
    (:func:`acceleration_regulariser`). Every row of the design has a unit direction, so the normal
    equations do not depend on the poses and one matrix serves every trajectory.
    """
    basis = np.zeros((steps, steps))  # v = basis @ (v_0, a_0, ..., a_{steps-2})
    basis[:, 0] = 1.0
    basis[:, 1:] = DT * np.tril(np.ones((steps, steps - 1)), k=-1)
    regulariser = acceleration_regulariser(steps - 1, kind)
    penalty = np.zeros((steps, steps))
    penalty[1:, 1:] = JERK_PENALTY * regulariser.T @ regulariser
    gram = DT**2 * basis.T @ basis + penalty
    return DT * basis @ np.linalg.solve(gram, basis.T)


def fit_velocity_profile(poses: np.ndarray, regulariser: VelocityRegulariser = "navsim") -> np.ndarray:
    """Regularised least-squares speed profile of the reference poses (LQR reference, section 1.3).

    Args:
        poses: (N, 41, 3) reference poses.
        regulariser: the acceleration penalty: NavSim's (default) or the jerk it is described with.
    Returns:
        (N, 40) speeds v_0..v_39.
    """
    displacement = np.diff(poses[..., :2], axis=1)  # (N, 40, 2)
    yaw = poses[:, :-1, 2]
    along = np.cos(yaw) * displacement[..., 0] + np.sin(yaw) * displacement[..., 1]  # (N, 40)
    return rows_times(along, _velocity_fit(along.shape[1], regulariser))


def fit_curvature_profile(poses: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Regularised least-squares curvature profile: heading change_k = kappa_k * v_k * DT (section 1.3).

    The unknowns are kappa_0 and the curvature rates, penalised by INITIAL_CURVATURE_PENALTY and
    CURVATURE_RATE_PENALTY. Written in the curvatures themselves (rate_j = (kappa_{j+1} - kappa_j) / DT)
    the normal equations are tridiagonal; the batched Thomas algorithm solves them exactly (they are
    diagonally dominant) and avoids batched LAPACK calls, which are slow for small matrices.

    Args:
        poses: (N, 41, 3) reference poses.
        velocity: (N, 40) the fitted speed profile.
    Returns:
        (N, 40) curvatures kappa_0..kappa_39 (1/m).
    """
    heading_change = wrap(np.diff(poses[..., 2], axis=1))  # (N, 40)
    b = velocity * DT
    steps = b.shape[1]
    coupling = CURVATURE_RATE_PENALTY / DT**2
    diagonal = b**2 + coupling * np.r_[1.0, np.full(steps - 2, 2.0), 1.0]
    diagonal[:, 0] += INITIAL_CURVATURE_PENALTY
    rhs = b * heading_change
    # Thomas algorithm, sub- and super-diagonal -coupling
    c_prime = np.empty_like(diagonal)
    d_prime = np.empty_like(diagonal)
    c_prime[:, 0] = -coupling / diagonal[:, 0]
    d_prime[:, 0] = rhs[:, 0] / diagonal[:, 0]
    for k in range(1, steps):
        denominator = diagonal[:, k] + coupling * c_prime[:, k - 1]
        c_prime[:, k] = -coupling / denominator
        d_prime[:, k] = (rhs[:, k] + coupling * d_prime[:, k - 1]) / denominator
    kappa = np.empty_like(diagonal)
    kappa[:, -1] = d_prime[:, -1]
    for k in range(steps - 2, -1, -1):
        kappa[:, k] = d_prime[:, k] - c_prime[:, k] * kappa[:, k + 1]
    return kappa


def _lateral_command(lateral: np.ndarray, velocity: np.ndarray, curvature: np.ndarray) -> np.ndarray:
    """One-shot LQR steering rate over the tracking horizon with the input held constant.

    Args:
        lateral: (N, 3) lateral error, heading error, steering angle.
        velocity: (N, H) linearisation speeds over the H = 10 horizon steps.
        curvature: (N, H) reference curvatures over the horizon.
    Returns:
        (N,) steering-rate command (rad/s).
    """
    vdt = velocity * DT
    steps = np.arange(velocity.shape[1]) * DT
    # zero-input response: e' = v psi, psi' = v (delta / L - kappa), delta constant (Euler)
    dpsi = vdt * (lateral[:, 2:3] / WHEELBASE - curvature)
    psi = lateral[:, 1:2] + np.cumsum(dpsi, axis=1) - dpsi  # psi_k, k = 0..H-1
    free = np.stack([lateral[:, 0] + (vdt * psi).sum(axis=1), lateral[:, 1] + dpsi.sum(axis=1), lateral[:, 2]], 1)
    free[:, 1:] = wrap(free[:, 1:])
    # response to a unit steering rate from the zero state (delta_k = k DT)
    dpsi_u = vdt * steps / WHEELBASE
    psi_u = np.cumsum(dpsi_u, axis=1) - dpsi_u
    gain = np.stack([(vdt * psi_u).sum(axis=1), dpsi_u.sum(axis=1), np.full(len(vdt), velocity.shape[1] * DT)], 1)
    q = np.asarray(Q_LATERAL)
    return -(gain * q * free).sum(axis=1) / ((gain * q * gain).sum(axis=1) + R_LATERAL)


def lqr_commands(state: np.ndarray, step: int, poses: np.ndarray, velocity: np.ndarray,
                 curvature: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NavSim's batch LQR at one step: acceleration and steering-rate commands.

    Args:
        state: (N, 7) current simulated states.
        step: index t of the current state (0..39).
        poses: (N, 41, 3) reference poses.
        velocity: (N, 40) fitted speed profile.
        curvature: (N, 40) fitted curvature profile.
    Returns:
        acceleration (N,) m/s^2 and steering rate (N,) rad/s.
    """
    last = velocity.shape[1] - 1
    reference = poses[:, step]
    dx, dy = state[:, X] - reference[:, 0], state[:, Y] - reference[:, 1]
    lateral_error = -dx * np.sin(reference[:, 2]) + dy * np.cos(reference[:, 2])
    heading_error = wrap(state[:, YAW] - reference[:, 2])
    v_reference = velocity[:, min(step + TRACKING_HORIZON, last)]
    window = curvature[:, np.minimum(step + np.arange(TRACKING_HORIZON), last)]  # padded with the last value
    v = state[:, V]
    # longitudinal: v_N = v + (H DT) a, cost Q (v_N - v_ref)^2 + R a^2
    b = TRACKING_HORIZON * DT
    accel = -Q_LONGITUDINAL * b * (v - v_reference) / (Q_LONGITUDINAL * b**2 + R_LONGITUDINAL)
    stopping = (v_reference <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY)
    accel = np.where(stopping, -STOPPING_GAIN * (v - v_reference), accel)
    linearisation = v[:, None] + accel[:, None] * DT * np.arange(TRACKING_HORIZON)
    lateral = np.stack([lateral_error, heading_error, state[:, STEER]], axis=1)
    steering_rate = np.where(stopping, 0.0, _lateral_command(lateral, linearisation, window))
    return accel, steering_rate


def bicycle_step(state: np.ndarray, accel_command: np.ndarray, steering_rate_command: np.ndarray) -> np.ndarray:
    """Kinematic bicycle, rear-axle reference, forward Euler with first-order command lags (section 1.4).

    Args:
        state: (N, 7) states at t.
        accel_command: (N,) m/s^2.
        steering_rate_command: (N,) rad/s.
    Returns:
        (N, 7) states at t + DT; the lateral acceleration is 0 and the speed is not clipped at 0 (as NavSim).
    """
    accel = state[:, AX] + DT / (DT + ACCEL_TIME_CONSTANT) * (accel_command - state[:, AX])
    ideal = state[:, STEER] + DT * steering_rate_command
    lagged = state[:, STEER] + DT / (DT + STEERING_TIME_CONSTANT) * (ideal - state[:, STEER])
    steering_rate = (lagged - state[:, STEER]) / DT
    out = np.empty_like(state)
    v, yaw = state[:, V], state[:, YAW]
    out[:, X] = state[:, X] + v * np.cos(yaw) * DT
    out[:, Y] = state[:, Y] + v * np.sin(yaw) * DT
    out[:, YAW] = wrap(yaw + v * np.tan(state[:, STEER]) / WHEELBASE * DT)
    out[:, V] = v + accel * DT
    out[:, AX] = accel
    out[:, AY] = 0.0
    out[:, STEER] = np.clip(state[:, STEER] + steering_rate * DT, -MAX_STEERING, MAX_STEERING)
    return out


def initial_state(pose: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """The logged state at t = 0 as a state row, steering angle 0 (NavSim's metric cache).

    Args:
        pose: (3,) world rear-axle pose.
        velocity: (2,) ego-frame (v_x, v_y); the bicycle uses v_x (NC and TTC read the full speed at t = 0 from
            the scene: ``pdm.ego_speed``).
        acceleration: (2,) ego-frame (a_x, a_y).
    Returns:
        (7,) state.
    """
    return np.array([pose[0], pose[1], pose[2], velocity[0], acceleration[0], acceleration[1], 0.0])


def simulate(poses: np.ndarray, start: np.ndarray, regulariser: VelocityRegulariser = "navsim") -> np.ndarray:
    """Track 10 Hz reference poses with the LQR and the bicycle model from one initial state.

    Args:
        poses: (N, 41, 3) world reference poses (only x, y, yaw are used, as in NavSim).
        start: (7,) initial state (``initial_state``).
        regulariser: the velocity fit's acceleration penalty (:func:`acceleration_regulariser`).
    Returns:
        (N, 41, 7) simulated states; row 0 is ``start``.
    """
    if poses.ndim != 3 or poses.shape[1:] != (NUM_STATES, 3):
        raise ValueError(f"reference poses must be (N, {NUM_STATES}, 3), got {poses.shape}")
    velocity = fit_velocity_profile(poses, regulariser)
    curvature = fit_curvature_profile(poses, velocity)
    states = np.empty(poses.shape[:2] + (STATE_SIZE,))
    states[:, 0] = start
    for step in range(NUM_STATES - 1):
        accel, steering_rate = lqr_commands(states[:, step], step, poses, velocity, curvature)
        states[:, step + 1] = bicycle_step(states[:, step], accel, steering_rate)
    return states


# ---------------------------------------------------------------------------------------- footprint
def ego_footprint(states: np.ndarray, shape: EgoShape = NAVSIM_EGO) -> tuple[np.ndarray, np.ndarray]:
    """Box centres (..., 2) and corners (..., 4, 2) of rear-axle states or poses (..., >= 3: x, y, yaw first);
    the front edge is FL-FR."""
    yaw = states[..., YAW]
    centre = states[..., :2] + shape.rear_axle_to_centre * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    return centre, oriented_box_corners(centre, yaw, shape.length, shape.width)


def boxes_intersect(centre_a: np.ndarray, yaw_a: np.ndarray, half_a: np.ndarray, centre_b: np.ndarray,
                    yaw_b: np.ndarray, half_b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented boxes; touching counts as intersecting (shapely ``intersects``).

    Args:
        centre_a: (P, 2) centres of the first boxes.
        yaw_a: (P,) their headings.
        half_a: (P, 2) or (2,) their half length and half width.
        centre_b: (P, 2) centres of the second boxes.
        yaw_b: (P,) their headings.
        half_b: (P, 2) or (2,) their half extents.
    Returns:
        (P,) bool.
    """
    half_a, half_b = np.broadcast_to(half_a, centre_a.shape), np.broadcast_to(half_b, centre_b.shape)
    d = centre_b - centre_a
    ca, sa, cb, sb = np.cos(yaw_a), np.sin(yaw_a), np.cos(yaw_b), np.sin(yaw_b)
    cr, sr = np.abs(np.cos(yaw_b - yaw_a)), np.abs(np.sin(yaw_b - yaw_a))
    separated = np.abs(d[:, 0] * ca + d[:, 1] * sa) > half_a[:, 0] + half_b[:, 0] * cr + half_b[:, 1] * sr
    separated |= np.abs(-d[:, 0] * sa + d[:, 1] * ca) > half_a[:, 1] + half_b[:, 0] * sr + half_b[:, 1] * cr
    separated |= np.abs(d[:, 0] * cb + d[:, 1] * sb) > half_b[:, 0] + half_a[:, 0] * cr + half_a[:, 1] * sr
    separated |= np.abs(-d[:, 0] * sb + d[:, 1] * cb) > half_b[:, 1] + half_a[:, 0] * sr + half_a[:, 1] * cr
    return ~separated


def segment_hits_box(p: np.ndarray, q: np.ndarray, centre: np.ndarray, yaw: np.ndarray,
                     half: np.ndarray) -> np.ndarray:
    """Whether segments touch oriented boxes (separating axes: the box's two and the segment's normal).

    Args:
        p: (P, 2) segment starts.
        q: (P, 2) segment ends.
        centre: (P, 2) box centres.
        yaw: (P,) box headings.
        half: (P, 2) half length and half width.
    Returns:
        (P,) bool.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    dp, dq = p - centre, q - centre
    px, py = dp[:, 0] * c + dp[:, 1] * s, -dp[:, 0] * s + dp[:, 1] * c
    qx, qy = dq[:, 0] * c + dq[:, 1] * s, -dq[:, 0] * s + dq[:, 1] * c
    separated = (np.minimum(px, qx) > half[:, 0]) | (np.maximum(px, qx) < -half[:, 0])
    separated |= (np.minimum(py, qy) > half[:, 1]) | (np.maximum(py, qy) < -half[:, 1])
    nx, ny = py - qy, qx - px  # normal of the segment
    separated |= np.abs(nx * px + ny * py) > half[:, 0] * np.abs(nx) + half[:, 1] * np.abs(ny)
    return ~separated
