"""The layouts of the flight diagram's vector signals, defined once.

Each layout is a named tuple of indices into the vector: a field of one number is an int, a
longer one a slice; `size` is the vector's length. Every module and test that reads a plant
state, a reference, the controller's state, the re-planner's status or a log row reads it by
these names. They are plain tuples of ints and slices, so numba-compiled code reads them as
constants too.
"""

from __future__ import annotations

import enum
from collections import namedtuple


def layout(typename, **sizes):
    """A layout of consecutive fields of the given sizes (a size of 1 gives an int index)."""
    fields, k = {}, 0
    for name, n in sizes.items():
        fields[name] = k if n == 1 else slice(k, k + n)
        k += n
    return namedtuple(typename, [*fields, "size"])(*fields.values(), k)


def groups(lay, **members):
    """Named slices covering runs of a layout's fields: {group: slice}, in the given order."""
    out = {}
    for name, (first, last) in members.items():
        a, b = getattr(lay, first), getattr(lay, last)
        out[name] = slice(
            a if isinstance(a, int) else a.start, b + 1 if isinstance(b, int) else b.stop
        )
    return out


# MultibodyPlant's state of the free body: quaternion (w, x, y, z) of R (body to map),
# position (m), angular velocity in the map frame (rad/s), velocity (m/s).
PLANT_STATE = layout("PlantState", quaternion=4, position=3, angular_velocity_world=3, velocity=3)

# The reference the controller tracks (map frame): position (m) and its first four time
# derivatives (m/s, m/s^2, m/s^3, m/s^4).
REFERENCE = layout("Reference", position=3, velocity=3, acceleration=3, jerk=3, snap=3)

# The Riccati generator's state x (Eq. 2): position (m), velocity (m/s), acceleration (m/s^2),
# jerk (m/s^3), map frame (its input u is the snap); and a way-point's output y_i (Eq. 3):
# position, velocity, acceleration. REFERENCE's first fields are x's.
TRAJECTORY_STATE = layout("TrajectoryState", position=3, velocity=3, acceleration=3, jerk=3)
WAYPOINT_OUTPUT = layout("WaypointOutput", position=3, velocity=3, acceleration=3)

# The IMU's output: the measured directions of r_1 ("up") and r_2 (magnetic), body frame,
# unitless, and the gyro (rad/s, body frame).
IMU = layout("Imu", v1=3, v2=3, gyro=3)

# The realistic inertial sensors' output (body frame): the accelerometer's specific force
# (m/s^2), the gyro (rad/s, with its bias) and the magnetometer (units of the field r_2).
INERTIAL = layout("Inertial", accel=3, gyro=3, magnetometer=3)

# The GNSS receiver's last delivered fix: position (m) and velocity (m/s), map frame, the
# time it was taken (s) and its sequence number (1 for the fix held before the flight).
GNSS_FIX = layout("GnssFix", position=3, velocity=3, time=1, sequence=1)

# The estimator's nominal state: position (m), velocity (m/s), map frame; the quaternion (w, x,
# y, z) of R (body to map); the gyro bias (rad/s, body frame).
NAV_STATE = layout("NavState", position=3, velocity=3, quaternion=4, gyro_bias=3)
# Its error state: dp (m), dv (m/s), dtheta (rad, body frame: R = R_hat Exp(dtheta)), db_g
# (rad/s); the covariance's rows and columns, the sigmas. The correction not yet passed to
# the output is its first three fields.
ERROR_STATE = layout("ErrorState", position=3, velocity=3, attitude=3, gyro_bias=3)
NAV_GROUPS = groups(NAV_STATE, position_velocity=("position", "velocity"))
ERROR_GROUPS = groups(
    ERROR_STATE, position_velocity=("position", "velocity"), correction=("position", "attitude")
)

# The estimator's state (estimator.estimator_tick). What the controller reads, the output
# [smoothing]: the IMU's layout (R_hat^T r_1, R_hat^T r_2, bias-corrected gyro) and p_hat,
# v_hat, with its quaternion (w, x, y, z). The filter's own estimate: its gyro bias
# (rad/s), the error state's standard deviations (12: p m, v m/s, theta rad, b_g rad/s),
# its nominal state (p, v, quaternion, b_g), the correction not yet passed to the output
# (dp, dv, dtheta), the covariance (12 x 12, row-major). Then the started flag, the last
# fix's sequence number and the head of the ring of past p, v estimates that follows (its
# length is the system's).
ESTIMATOR_STATE = layout(
    "EstimatorState",
    imu=IMU.size,
    position_velocity=6,
    quaternion=4,
    gyro_bias=3,
    sigma=12,
    nominal=13,
    residual=9,
    covariance=144,
    started=1,
    fix_sequence=1,
    ring_head=1,
)
# The estimate's output ports (controller.add_controller): what the control law read, and
# the navigation solution for the log and for perception.
ESTIMATOR_OUTPUTS = groups(
    ESTIMATOR_STATE,
    imu=("imu", "imu"),
    navigation=("position_velocity", "nominal"),
)

# The position/velocity sensor's output (map frame): m, m/s.
POSITION_VELOCITY = layout("PositionVelocity", position=3, velocity=3)

# The controller's state, held between ticks: the command the law asks for (N, N m body
# frame), the pointing command b2_d and thrust direction b3_d (map frame), the attitude
# filter's rate estimate (rad/s, body), quaternion and started flag, the commanded heading
# psi (rad), psi' (rad/s) and started flag, the rotor thrust commands (N).
CONTROLLER_STATE = layout(
    "ControllerState",
    thrust=1,
    torque=3,
    pointing_command=3,
    thrust_direction_command=3,
    rate_estimate=3,
    quaternion=4,
    filter_started=1,
    heading=1,
    heading_rate=1,
    heading_started=1,
    rotors=4,
    position_integral=3,
)
# The controller's output ports, one per group (controller.add_controller).
CONTROLLER_OUTPUTS = groups(
    CONTROLLER_STATE,
    command=("thrust", "torque"),
    pointing=("pointing_command", "thrust_direction_command"),
    filter=("rate_estimate", "filter_started"),
    heading=("heading", "heading_started"),
    rotors=("rotors", "rotors"),
    integral=("position_integral", "position_integral"),
)

# The controller's command port (its state's first group): the collective thrust (N) and the
# body torque (N m, body frame); its pointing port: b2_d and b3_d (map frame, unit); its
# heading port: psi (rad), psi' (rad/s) and the started flag.
COMMAND = layout("Command", thrust=1, torque=3)
POINTING = layout("Pointing", pointing_command=3, thrust_direction_command=3)
HEADING = layout("Heading", heading=1, heading_rate=1, started=1)

# A generalized force on the free body, as MultibodyPlant orders its velocities: torque (N m),
# then force (N), map frame.
GENERALIZED_FORCE = layout("GeneralizedForce", torque=3, force=3)
# The air's log rows (wind.Aerodynamics): the wind at the vehicle (m/s, map frame) and the
# generalized force the air applies.
AIR_LOG = layout("AirLog", wind_velocity=3, generalized_force=GENERALIZED_FORCE.size)

# Perception's world model (perception.World), as numba reads it: an unmapped cylinder (m,
# local frame: centre, radius, the ground's height at its centre, its top), and the DEM's
# grid (its first pixel centre, spacing, m, and 1.0 when the ground is flat z = 0).
CYLINDER = layout("Cylinder", x=1, y=1, radius=1, base=1, top=1)
DEM_GRID = layout("DemGrid", x0=1, y0=1, dx=1, dy=1, flat=1)


# The re-planner's status: its mode (Mode), the obstacle of the last episode (-1:
# none), the time shift of the global trajectory (s), the episode count, the last episode's
# start (s).
class Mode(enum.IntEnum):
    """The re-planner's mode: in its state, in an episode's plan, and on its status port."""

    IDLE = 0  # watching: the global trajectory passes
    AVOIDING = 1  # the carrot moves through the field toward the next corner
    RESUMED = 2  # the global trajectory, delayed by the detours
    BLOCKED = 3  # stopped: no way past the obstacle, or the escape did not reach the corner
    MERGING = 4  # the chain's error from the delayed global trajectory decays
    ENDED = 5  # at rest where the path ahead is out of reach to its end: the flight ends


REPLANNER_STATUS = layout(
    "ReplannerStatus", mode=1, obstacle=1, time_shift_s=1, episodes=1, episode_start_s=1
)

# The flight log's rows, one logger at the controller's samples (diagram.build_closed_loop).
FLIGHT_LOG = layout(
    "FlightLog",
    state=PLANT_STATE.size,
    reference=REFERENCE.size,
    command=COMMAND.size,
    pointing=POINTING.size,
    heading=HEADING.size,
    rotors=4,
    imu=IMU.size,
)
