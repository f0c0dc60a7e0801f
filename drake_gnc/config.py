"""Typed mission configuration: `mission.yaml` -> `Mission`, validated at the edge.

Every key but `map` is optional; defaults are the paper's values (Sec. 3) where it gives one.
Unknown keys, wrong types and out-of-range values raise `InputError(file, key, ...)`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from drake_gnc.errors import InputError
from drake_gnc.world.georef import georeference
from drake_gnc.world.obstacles import Obstacle


def _f(default, yaml_key=None, lo=None, hi=None, lo_open=False, doc=""):
    """A float field with its YAML key and range (lo < v if lo_open else lo <= v; v <= hi)."""
    meta = {"yaml": yaml_key, "lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc}
    return field(default=default, metadata=meta)


def _i(default, yaml_key=None, lo=None, hi=None, doc=""):
    """An integer field with its YAML key and range (lo <= v <= hi)."""
    meta = {"yaml": yaml_key, "lo": lo, "hi": hi, "integer": True, "doc": doc}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class TrajectoryConfig:
    """Weights of the Riccati generator (Sec. 2.3.2): S = diag(s_b, s_v, s_a) per axis, Q = q I,
    R = r I. Q = 0 makes the optimum exactly piecewise degree-7 polynomial (docs/trajectory.md
    [polynomial])."""

    s_position: float = _f(1.0e4, lo=0.0, lo_open=True)
    s_velocity: float = _f(1.0e3, lo=0.0, lo_open=True)
    s_acceleration: float = _f(10.0, lo=0.0, lo_open=True)
    q: float = _f(0.0, lo=0.0)
    r: float = _f(1.0, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class VehicleConfig:
    """Quadrotor of Sec. 3: m = 4.34 kg, J = diag(0.0820, 0.0845, 0.1377) kg m^2 (the printed
    0.820 is a misprint, docs/errata.md); arm and rotor moment ratio shape the mixer. The
    airframe is a sphere of `radius` (half-span with rotors: 0.315 m arm + 0.12 m rotor) for
    clearance and map inflation; each rotor gives a thrust in [0, rotor_max_thrust]."""

    mass_kg: float = _f(4.34, "mass", lo=0.0, lo_open=True)
    inertia_kg_m2: tuple = field(default=(0.0820, 0.0845, 0.1377), metadata={"yaml": "inertia"})
    gravity_m_s2: float = _f(9.81, "gravity", lo=0.0, lo_open=True)
    arm_length_m: float = _f(0.315, "arm_length", lo=0.0, lo_open=True)
    moment_ratio_m: float = _f(0.0245, "moment_ratio", lo=0.0, lo_open=True)
    radius_m: float = _f(0.435, "radius", lo=0.0, lo_open=True)
    rotor_max_thrust_n: float = _f(30.0, "rotor_max_thrust", lo=0.0, lo_open=True)
    # Rotors (docs/wind.md [rotors]): first-order lag of each rotor's thrust behind its
    # command (s; 0: ideal), and the plant's thrust and yaw-moment coefficients off the
    # controller's model by these fractions.
    motor_time_constant_s: float = _f(0.0, "motor_time_constant", lo=0.0, hi=1.0)
    thrust_error: float = _f(0.0, lo=-0.5, hi=1.0)
    moment_error: float = _f(0.0, lo=-0.5, hi=1.0)
    # Model mismatch: the controller's mass and inertia are the plant's x (1 + these).
    mass_error: float = _f(0.0, lo=-0.5, hi=1.0)
    inertia_error: float = _f(0.0, lo=-0.5, hi=1.0)
    # Drag (docs/wind.md [drag]), felt only where the mission has a `wind` section: linear
    # rotor drag per body axis (x, y, z), N s/m, and the frame's quadratic drag
    # (rho C_d A / 2), N s^2/m^2.
    rotor_drag_n_s_m: tuple = field(default=(0.4, 0.4, 0.1), metadata={"yaml": "rotor_drag"})
    parasitic_drag_n_s2_m2: float = _f(0.03, "parasitic_drag", lo=0.0)


@dataclass(frozen=True)
class WindConfig:
    """The air (docs/wind.md): a mean wind in the map frame and Dryden turbulence of
    horizontal intensity `gust_std` (MIL-F-8785C low altitude; 0: none). A mission without a
    `wind` section flies the paper's drag-free plant; with one, still air included, the
    vehicle's drag acts."""

    mean_m_s: tuple = field(default=(0.0, 0.0, 0.0), metadata={"yaml": "mean"})
    gust_std_m_s: float = _f(0.0, "gust_std", lo=0.0, hi=10.0)
    # The gusts and the drag are sampled at this rate and held: the turbulence's bandwidth
    # is under 1 Hz at these heights, and the drag changes by millinewtons in 10 ms.
    rate_hz: float = _f(100.0, "rate", lo=1.0, hi=10000.0)


@dataclass(frozen=True)
class SensorConfig:
    """IMU of Sec. 3.4: k = 2 known inertial directions seen in the body frame plus the gyro,
    each with additive white noise of variance 5e-4 per component, sampled at 500 Hz."""

    rate_hz: float = _f(500.0, lo=1.0, hi=10000.0)
    vector_noise_variance: float = _f(5.0e-4, lo=0.0)
    gyro_noise_variance: float = _f(5.0e-4, lo=0.0)
    position_noise_std_m: float = _f(0.0, "position_noise_std", lo=0.0)
    velocity_noise_std_m_s: float = _f(0.0, "velocity_noise_std", lo=0.0)
    # r_1: "up" as an accelerometer at rest sees it; r_2: a local magnetic field direction
    # (inclination 60 deg, pointing north and down).
    gravity_direction: tuple = field(default=(0.0, 0.0, 1.0), metadata={"yaml": None})
    magnetic_direction: tuple = field(default=(0.0, 0.5, -0.8660254037844386), metadata={})
    # paper: the vector IMU above and exact position and velocity; realistic: accelerometer,
    # gyro with drifting bias, magnetometer and GNSS, fused by the estimator
    # (docs/estimator.md [sensors]), with their own noises below: a BMI088-class IMU, whose
    # gyro is some six times quieter than the paper's.
    model: str = field(default="paper", metadata={"choices": ("paper", "realistic")})
    accel_noise_std_m_s2: float = _f(0.03, "accel_noise_std", lo=0.0, doc="per sample")
    gyro_noise_std_rad_s: float = _f(0.004, "gyro_noise_std", lo=0.0, doc="per sample")
    magnetometer_noise_std: float = _f(0.01, lo=0.0, doc="per sample, units of r_2")
    gnss_rate_hz: float = _f(10.0, "gnss_rate", lo=0.0, lo_open=True, hi=1000.0)
    gnss_position_std_m: float = _f(0.02, "gnss_position_std", lo=0.0, lo_open=True)
    gnss_velocity_std_m_s: float = _f(0.05, "gnss_velocity_std", lo=0.0, lo_open=True)
    gnss_latency_s: float = _f(0.05, "gnss_latency", lo=0.0, hi=10.0)
    gyro_bias_std_rad_s: float = _f(0.01, "gyro_bias_std", lo=0.0, doc="before the flight")
    gyro_bias_walk: float = _f(1.0e-4, lo=0.0, doc="rad/s per sqrt(s)")
    # Near steel trellis wires: this field (map frame, units of r_2) is added at a row and
    # fades as exp(-d / reach) with the distance d from it.
    magnetic_disturbance: tuple = field(default=(0.0, 0.0, 0.0), metadata={})
    magnetic_disturbance_reach_m: float = _f(
        0.5, "magnetic_disturbance_reach", lo=0.0, lo_open=True
    )
    # The lidar the re-planner's obstacles are estimated from (docs/perception.md).
    lidar_range_m: float = _f(8.0, "lidar_range", lo=0.0, lo_open=True, hi=200.0)
    lidar_channels: float = _f(8.0, lo=2.0, hi=128.0, doc="beams spread over the vertical")
    lidar_vertical_fov_deg: float = _f(30.0, "lidar_vertical_fov", lo=0.0, lo_open=True, hi=180.0)
    lidar_horizontal_fov_deg: float = _f(
        360.0, "lidar_horizontal_fov", lo=0.0, lo_open=True, hi=360.0, doc="centred on b_2"
    )
    lidar_resolution_deg: float = _f(2.0, "lidar_resolution", lo=0.05, hi=90.0, doc="azimuth step")
    lidar_rate_hz: float = _f(10.0, "lidar_rate", lo=0.0, lo_open=True, hi=1000.0)
    lidar_noise_std_m: float = _f(0.02, "lidar_noise_std", lo=0.0)
    lidar_max_obstacle_radius_m: float = _f(
        1.5, "lidar_max_obstacle_radius", lo=0.0, lo_open=True, doc="a larger fit is refused"
    )
    # The estimator's output takes each GNSS correction over this time constant (PX4's
    # output predictor does the same): a step would jolt the controller (0: at once).
    output_time_constant_s: float = _f(0.2, "output_time_constant", lo=0.0, hi=10.0)
    # The estimator's start: a pre-flight alignment at rest, over this long (GNSS fixes
    # averaged), with these attitude errors (deg).
    alignment_time_s: float = _f(10.0, "alignment_time", lo=0.0)
    alignment_tilt_std_deg: float = _f(0.5, "alignment_tilt_std", lo=0.0, hi=90.0)
    alignment_heading_std_deg: float = _f(3.0, "alignment_heading_std", lo=0.0, hi=180.0)


@dataclass(frozen=True)
class ControllerConfig:
    """Gains of the vector-measurement geometric controller (Eqs. 21-31, docs/controller.md)."""

    k_x: float = _f(70.0, lo=0.0, lo_open=True, doc="position gain, N/m")
    k_v: float = _f(31.0, lo=0.0, lo_open=True, doc="velocity gain, N s/m")
    rho: tuple = field(default=(300.0, 150.0), metadata={"doc": "weights of the vectors, 1/s^2"})
    # Per body axis: yaw's stiffness comes from the magnetic vector's horizontal part alone
    # (rho_2 |r_2 x e_3|^2, about 38 1/s^2), so a yaw rate gain as high as roll's would make
    # yaw overdamped with a 1 s pole; 12 1/s damps it critically.
    k_omega: tuple = field(
        default=(40.0, 40.0, 12.0), metadata={"doc": "angular-rate gains [rate-gain], 1/s"}
    )
    max_position_feedback_n: float = _f(
        20.0, "max_position_feedback", lo=0.0, lo_open=True, doc="saturation [saturation]"
    )
    max_closing_speed_m_s: float = _f(
        2.0, "max_closing_speed", lo=0.0, lo_open=True, doc="nested saturation [saturation], m/s"
    )
    # Integral action on the position error (not in the paper: 0 keeps its controller):
    # docs/controller.md [integral].
    k_i: float = _f(0.0, lo=0.0, doc="integral gain, N/(m s); unset: WINDY_K_I in air")
    max_integral_force_n: float = _f(8.0, "max_integral_force", lo=0.0, doc="its bound, N")
    # mahony: our complementary filter inside the controller [filter]; ekf: the estimator's
    # attitude (docs/estimator.md), which the realistic sensors need and default to.
    attitude_filter: str = field(default="mahony", metadata={"choices": ("none", "mahony", "ekf")})
    filter_k_p: float = _f(2.0, lo=0.0, lo_open=True, doc="Mahony vector gain, 1/s")
    filter_k_rate: float = _f(40.0, lo=0.0, lo_open=True, doc="rate-observer gain, 1/s")
    # The commanded heading (docs/pointing.md): its bounds keep the yaw torque it asks
    # (J_zz max_yaw_accel, 0.28 N m) well inside what the rotors give at hover (about 1 N m).
    max_yaw_rate_rad_s: float = _f(1.0, "max_yaw_rate", lo=0.0, lo_open=True, doc="rad/s")
    max_yaw_accel_rad_s2: float = _f(2.0, "max_yaw_accel", lo=0.0, lo_open=True, doc="rad/s^2")
    pointing_hold_radius_m: float = _f(
        1.0, "pointing_hold_radius", lo=0.0, lo_open=True, doc="heading held this near S_p, m"
    )


@dataclass(frozen=True)
class ReplannerConfig:
    """Improved APF (Eqs. 14-19, docs/replanner.md)."""

    d_det_m: float = _f(2.1, "d_det", lo=0.0, lo_open=True)
    d_o_m: float = _f(2.1, "d_o", lo=0.0, lo_open=True)
    k_att: float = _f(1.0, lo=0.0, lo_open=True)
    k_rep: float = _f(2.0, lo=0.0, lo_open=True)
    n: float = _f(2.0, lo=0.0, lo_open=True)
    max_speed_m_s: float = _f(1.0, "max_speed", lo=0.0, lo_open=True)
    max_accel_m_s2: float = _f(1.0, "max_accel", lo=0.0, lo_open=True)
    clearance_m: float = _f(
        0.05, "clearance", lo=0.0, doc="kept beyond vehicle.radius + safety_radius, m"
    )
    max_climb_m: float = _f(1.5, "max_climb", lo=0.0, doc="above altitude_agl to fly over, m")
    wall_influence_m: float = _f(0.5, "wall_influence", lo=0.0, lo_open=True)
    range_rate_hz: float = _f(50.0, "range_rate", lo=1.0, hi=10000.0)
    # Above the APF (docs/replanner.md [search]): `search` finds a way round, back or over
    # when the APF is blocked; `none` is the paper's APF alone.
    detour: str = field(default="search", metadata={"choices": ("search", "none")})
    reach_m: float = _f(
        0.2, "reach", lo=0.0, lo_open=True, doc="m from its goal at which the APF has reached it"
    )
    no_progress_s: float = _f(
        10.0, "no_progress", lo=0.0, lo_open=True,
        doc="s without coming 5 cm nearer the goal before the detour is planned again",
    )  # fmt: skip
    look_s: float = _f(
        6.0, "look", lo=0.0, doc="s held at the ceiling to see a top the lidar has not seen"
    )


@dataclass(frozen=True)
class VerdictConfig:
    """When a flight is not a completed mission, beyond touching anything, a rotor limit or
    the re-planner giving up: tracking or pointing worse than these after the transient, or
    less of the flyable corridors covered than min_coverage."""

    max_position_error_m: float = _f(0.2, "max_position_error", lo=0.0, lo_open=True)
    max_pointing_error_deg: float = _f(15.0, "max_pointing_error", lo=0.0, lo_open=True)
    # The share of the flyable corridors' length (less what was truly blocked) a completed
    # flight has flown, and a plan must cover to be flown (docs/coverage.md [verdict]).
    min_coverage: float = _f(0.95, lo=0.0, hi=1.0)


@dataclass(frozen=True)
class ExportConfig:
    """The autopilot mission files of a georeferenced mission (docs/flying.md)."""

    # Items in one file: PX4's mission store and many ground stations hold a few hundred;
    # a mission that needs more is refused (docs/flying.md [limits]).
    max_items: int = _i(500, lo=10, hi=65535)
    # home: heights relative to the take-off point (MAV_FRAME_GLOBAL_RELATIVE_ALT); terrain:
    # heights over the DEM's ground (MAV_FRAME_GLOBAL_TERRAIN_ALT).
    altitude_reference: str = field(default="home", metadata={"choices": ("home", "terrain")})


@dataclass(frozen=True)
class LogConfig:
    """What `fly` stores of the flight (the metrics are computed from every sample)."""

    # Hz at which log.npz is stored; None: every controller sample (docs/contracts.md).
    rate_hz: float | None = field(
        default=None, metadata={"yaml": "rate", "lo": 0.0, "lo_open": True, "hi": 10000.0,
                                "optional_number": True}
    )  # fmt: skip


@dataclass(frozen=True)
class Mission:
    path: Path
    map: Path | None = None  # ROS occupancy map; or `field` (vector data), exactly one
    dem: Path | None = None
    field: Path | None = None
    # Georeference (docs/georeference.md): a projected CRS in which the map origin and the
    # obstacles are given, or the WGS84 position of the map frame's origin; at most one.
    crs: str | None = None
    origin_lla: tuple | None = None
    field_resolution_m: float = _f(0.05, "field_resolution", lo=0.0, lo_open=True, hi=10.0)
    canopy_width_m: float = _f(0.6, "canopy_width", lo=0.0, lo_open=True)
    altitude_agl_m: float = _f(2.0, "altitude_agl", lo=0.0, lo_open=True)
    cruise_speed_m_s: float = _f(1.0, "cruise_speed", lo=0.0, lo_open=True, hi=20.0)
    waypoint_interval_s: float = _f(4.0, "waypoint_interval", lo=0.0, lo_open=True)
    swath_width_m: float = _f(2.5, "swath_width", lo=0.0, lo_open=True)
    safety_radius_m: float = _f(0.3, "safety_radius", lo=0.0)
    pointing_target: str | tuple = "centroid"
    obstacles: tuple = ()
    seed: int = 0
    trajectory: TrajectoryConfig = TrajectoryConfig()
    vehicle: VehicleConfig = VehicleConfig()
    sensors: SensorConfig = SensorConfig()
    controller: ControllerConfig = ControllerConfig()
    replanner: ReplannerConfig = ReplannerConfig()
    verdict: VerdictConfig = VerdictConfig()
    export: ExportConfig = ExportConfig()
    log: LogConfig = LogConfig()
    wind: WindConfig | None = None
    # Battery sorties (docs/sorties.md): seconds of flight per battery, take-off to landing
    # (None: one sortie, unlimited), the share of it kept in reserve, the pad's battery swap,
    # and home, the take-off and landing point [x, y] (map frame; None: the first corner).
    endurance_s: float | None = None
    endurance_reserve: float = _f(0.2, "endurance_reserve", lo=0.0, hi=0.9)
    battery_swap_s: float = _f(120.0, "battery_swap", lo=0.0)
    home: tuple | None = None

    @property
    def sorties(self):
        """Flown from home in sorties (take-off, coverage, landing), not from the first corner
        in mid-air as the paper flies."""
        return self.endurance_s is not None or self.home is not None

    def with_seed(self, seed: int) -> Mission:
        return dataclasses.replace(self, seed=int(seed))


_SECTIONS = {
    "trajectory": TrajectoryConfig,
    "vehicle": VehicleConfig,
    "sensors": SensorConfig,
    "controller": ControllerConfig,
    "replanner": ReplannerConfig,
    "verdict": VerdictConfig,
    "export": ExportConfig,
    "log": LogConfig,
    "wind": WindConfig,
}


_PATHS = ("map", "dem", "field")
_OPTIONAL = ("crs", "origin_lla", "endurance", "home")  # null by default, parsed one by one


def _yaml_key(f):
    return f.metadata.get("yaml") or f.name


def _number(file, key, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(file, key, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise InputError(file, key, f"expected a finite number, got {value!r}")
    return value


def _check_range(file, key, value, meta):
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value <= lo if meta.get("lo_open") else value < lo):
        raise InputError(file, key, f"must be {'>' if meta.get('lo_open') else '>='} {lo}")
    if hi is not None and value > hi:
        raise InputError(file, key, f"must be <= {hi}")


def _vector(file, key, value, n):
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InputError(file, key, f"expected a list of {n} numbers, got {value!r}")
    return tuple(_number(file, f"{key}[{i}]", v) for i, v in enumerate(value))


def _parse_fields(cls, data, file, prefix, skip=()):
    """Fill the dataclass `cls` from the mapping `data`, checking keys, types and ranges."""
    if not isinstance(data, dict):
        raise InputError(file, prefix or "(top level)", "expected a mapping")
    fields = {_yaml_key(f): f for f in dataclasses.fields(cls) if f.name not in skip}
    for key in data:
        if key not in fields:
            raise InputError(file, f"{prefix}{key}", "unknown key")
    values = {}
    for key, f in fields.items():
        if key not in data:
            continue
        full = f"{prefix}{key}"
        value = data[key]
        if isinstance(f.default, float):
            value = _number(file, full, value)
            _check_range(file, full, value, f.metadata)
        elif f.metadata.get("optional_number"):
            if value is not None:
                value = _number(file, full, value)
                _check_range(file, full, value, f.metadata)
        elif f.metadata.get("integer"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise InputError(file, full, f"expected a whole number, got {value!r}")
            _check_range(file, full, value, f.metadata)
        elif isinstance(f.default, tuple) and f.default:
            value = _vector(file, full, value, len(f.default))
        elif "choices" in f.metadata:
            if value not in f.metadata["choices"]:
                raise InputError(file, full, f"must be one of {', '.join(f.metadata['choices'])}")
        values[f.name] = value
    return values


def _parse_obstacle(file, i, item):
    key = f"obstacles[{i}]"
    if not isinstance(item, dict):
        raise InputError(file, key, "expected a mapping with x, y, radius, height")
    for k in item:
        if k not in ("x", "y", "radius", "height"):
            raise InputError(file, f"{key}.{k}", "unknown key")
    vals = {}
    for k in ("x", "y", "radius", "height"):
        if k not in item:
            raise InputError(file, f"{key}.{k}", "missing")
        vals[k] = _number(file, f"{key}.{k}", item[k])
    for k in ("radius", "height"):
        if vals[k] <= 0:
            raise InputError(file, f"{key}.{k}", "must be > 0")
    return Obstacle(**vals)


def read_yaml(path) -> dict:
    """A YAML file's top-level mapping; InputError for an unreadable file or bad YAML."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(path, "(file)", f"cannot read: {e.strerror or e}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "(file)"
        raise InputError(path, where, f"not valid YAML: {getattr(e, 'problem', e)}") from None
    if not isinstance(data, dict):
        raise InputError(path, "(top level)", "expected a mapping of keys")
    return data


def load_mission(path) -> Mission:
    """Read and validate `mission.yaml`; relative paths in it are relative to the file."""
    return parse_mission(read_yaml(path), path)


def parse_mission(data: dict, path) -> Mission:
    """Validate a mission's mapping as read from `path` (relative paths resolve beside it)."""
    path = Path(path)
    data = dict(data)
    special = (*_PATHS, *_OPTIONAL, "pointing_target", "obstacles", "seed", *_SECTIONS)
    plain = {k: v for k, v in data.items() if k not in special}
    values = _parse_fields(
        Mission,
        plain,
        path,
        "",
        skip=("path", *_PATHS, *_OPTIONAL, "pointing_target", "obstacles", "seed")
        + tuple(_SECTIONS)
        + ("endurance_s",),
    )
    values.update(_parse_paths(data, path))
    values.update(_parse_georeference(data, path))
    values.update(_parse_sorties(data, path))
    values.update(_parse_flight(data, path))
    values.update(_parse_sections(data, path))
    mission = Mission(path=path.resolve(), **values)
    mission = _integral_by_default(mission, data.get("controller"))
    _check_consistency(mission)
    georeference(mission)  # an unknown or unusable CRS is bad input now, not later
    return mission


# controller.k_i when a mission leaves it unset and flies in air (a `wind` section: drag
# acts) or in the realistic world (mass error, rotor lag): docs/controller.md [integral].
WINDY_K_I_N_PER_M_S = 40.0


def _integral_by_default(mission, controller_data):
    """`mission` with integral action on when it flies in air or in the realistic world and
    its `controller` section does not set `k_i` (the paper's world keeps the paper's 0)."""
    given = isinstance(controller_data, dict) and "k_i" in controller_data
    if given or (mission.wind is None and mission.sensors.model != "realistic"):
        return mission
    controller = dataclasses.replace(mission.controller, k_i=WINDY_K_I_N_PER_M_S)
    return dataclasses.replace(mission, controller=controller)


def _parse_paths(data, path):
    """`map` or `field` (exactly one), `dem`: files beside the mission."""
    given = [k for k in ("map", "field") if data.get(k) is not None]
    if not given:
        raise InputError(
            path, "map", "missing (path of the ROS occupancy map YAML, or `field`: vector data)"
        )
    if len(given) == 2:
        raise InputError(path, "field", "give either `map` or `field`, not both")
    values = {}
    for key in _PATHS:
        if key in data and data[key] is not None:
            if not isinstance(data[key], str) or not data[key]:
                raise InputError(path, key, f"expected a file path, got {data[key]!r}")
            values[key] = (path.parent / data[key]).resolve()
    return values


def _parse_georeference(data, path):
    """`crs` or `origin_lla` (at most one)."""
    if data.get("crs") is not None and data.get("origin_lla") is not None:
        raise InputError(path, "origin_lla", "give either `crs` or `origin_lla`, not both")
    values = {}
    if data.get("crs") is not None:
        if not isinstance(data["crs"], str) or not data["crs"]:
            raise InputError(
                path, "crs", f"expected a CRS name such as EPSG:32632, got {data['crs']!r}"
            )
        values["crs"] = data["crs"]
    if data.get("origin_lla") is not None:
        lat, lon, alt = _vector(path, "origin_lla", data["origin_lla"], 3)
        if not -90.0 < lat < 90.0:
            raise InputError(path, "origin_lla[0]", "latitude must be in (-90, 90) deg")
        if not -180.0 <= lon <= 180.0:
            raise InputError(path, "origin_lla[1]", "longitude must be in [-180, 180] deg")
        values["origin_lla"] = (lat, lon, alt)
    return values


def _parse_sorties(data, path):
    """`endurance` (s) and `home` ([x, y])."""
    values = {}
    if data.get("endurance") is not None:
        values["endurance_s"] = _number(path, "endurance", data["endurance"])
        if values["endurance_s"] <= 0:
            raise InputError(path, "endurance", "must be > 0 (s of flight per battery)")
    if data.get("home") is not None:
        values["home"] = _vector(path, "home", data["home"], 2)
    return values


def _parse_flight(data, path):
    """`pointing_target`, `seed` and `obstacles`."""
    values = {}
    if "pointing_target" in data:
        pt = data["pointing_target"]
        values["pointing_target"] = (
            "centroid" if pt == "centroid" else _vector(path, "pointing_target", pt, 3)
        )
    if "seed" in data:
        seed = data["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(path, "seed", f"expected a non-negative integer, got {seed!r}")
        values["seed"] = seed
    obstacles = data.get("obstacles") or []
    if not isinstance(obstacles, list):
        raise InputError(path, "obstacles", "expected a list of cylinders")
    values["obstacles"] = tuple(_parse_obstacle(path, i, o) for i, o in enumerate(obstacles))
    return values


def _parse_sections(data, path):
    """The sections (`vehicle`, `sensors`, ...), each a typed dataclass; the realistic
    sensors' attitude filter is the estimator's."""
    values = {}
    for name, cls in _SECTIONS.items():
        if data.get(name) is not None:
            values[name] = cls(**_parse_fields(cls, data[name], path, f"{name}."))
    if values.get("sensors", SensorConfig()).model == "realistic":
        # The accelerometer measures specific force, not "up": the attitude is the estimator's.
        ctrl = values.get("controller", ControllerConfig())
        if "attitude_filter" not in (data.get("controller") or {}):
            values["controller"] = dataclasses.replace(ctrl, attitude_filter="ekf")
        elif ctrl.attitude_filter != "ekf":
            raise InputError(
                path,
                "controller.attitude_filter",
                "sensors.model realistic needs ekf: its accelerometer measures specific force, "
                "not the vertical the other filters read",
            )
    return values


def _check_consistency(m: Mission):
    """What no single key's range can say: the keys that must agree with each other."""
    _check_vehicle(m)
    _check_clocks(m)
    if m.sensors.model == "realistic":
        _check_realistic_sensors(m)
    _check_directions(m)


def _check_vehicle(m: Mission):
    p = m.path
    if min(m.vehicle.inertia_kg_m2) <= 0:
        raise InputError(p, "vehicle.inertia", "must be positive")
    weight = m.vehicle.mass_kg * m.vehicle.gravity_m_s2
    if 4.0 * m.vehicle.rotor_max_thrust_n <= 1.2 * weight:
        raise InputError(
            p,
            "vehicle.rotor_max_thrust",
            f"four rotors of {m.vehicle.rotor_max_thrust_n:g} N leave no margin to fly "
            f"{weight:.1f} N (need over {1.2 * weight / 4.0:.1f} N each)",
        )
    tau, period = m.vehicle.motor_time_constant_s, 1.0 / m.sensors.rate_hz
    if 0.0 < tau < 0.25 * period:
        raise InputError(
            p,
            "vehicle.motor_time_constant",
            f"{tau:g} s is under a quarter of the control period ({period * 1e3:g} ms): such a "
            "lag is over within a tick; give 0 (ideal rotors)",
        )
    if min(m.vehicle.rotor_drag_n_s_m) < 0:
        raise InputError(p, "vehicle.rotor_drag", "must be >= 0")
    if min(m.controller.rho) <= 0:
        raise InputError(p, "controller.rho", "must be positive")
    if min(m.controller.k_omega) <= 0:
        raise InputError(p, "controller.k_omega", "must be positive")


def _check_clocks(m: Mission):
    """Every clock ticks a whole number of control ticks apart."""
    clocks = [("replanner.range_rate", m.replanner.range_rate_hz)]
    if m.wind is not None:
        clocks.append(("wind.rate", m.wind.rate_hz))
    for key, rate in clocks:
        ticks = m.sensors.rate_hz / rate
        if abs(ticks - round(ticks)) > 1e-9 * ticks or round(ticks) < 1:
            raise InputError(
                m.path,
                key,
                f"{rate:g} Hz is not sensors.rate_hz ({m.sensors.rate_hz:g} Hz) over a whole "
                "number: its updates must fall on the controller's ticks",
            )


def _check_realistic_sensors(m: Mission):
    p, sens = m.path, m.sensors
    for key in ("gnss_rate", "lidar_rate"):
        ticks = sens.rate_hz / getattr(sens, f"{key}_hz")
        if abs(ticks - round(ticks)) > 1e-9 * ticks or round(ticks) < 1:
            raise InputError(p, f"sensors.{key}", "must be sensors.rate_hz over a whole number")
    if sens.lidar_channels != round(sens.lidar_channels):
        raise InputError(p, "sensors.lidar_channels", "must be a whole number")
    latency = sens.gnss_latency_s * sens.rate_hz
    if abs(latency - round(latency)) > 1e-6:
        raise InputError(p, "sensors.gnss_latency", "must be a whole number of control ticks")
    if sens.gnss_latency_s * sens.gnss_rate_hz >= 1.0 - 1e-9:
        raise InputError(
            p, "sensors.gnss_latency", "must be less than the fixes' period, 1 / gnss_rate"
        )


def _check_directions(m: Mission):
    """The two measured directions: non-zero and not parallel."""
    p = m.path
    for key, v in (
        ("gravity_direction", m.sensors.gravity_direction),
        ("magnetic_direction", m.sensors.magnetic_direction),
    ):
        if math.hypot(*v) < 1e-9:
            raise InputError(p, f"sensors.{key}", "must be a non-zero vector")
    g = _unit(m.sensors.gravity_direction)
    b = _unit(m.sensors.magnetic_direction)
    if abs(sum(x * y for x, y in zip(g, b, strict=True))) > 0.99:
        raise InputError(p, "sensors.magnetic_direction", "nearly parallel to gravity's")


def _unit(v):
    n = math.hypot(*v)
    return tuple(x / n for x in v)
