"""Theorem 1 (paper Sec. 2.4.3; docs/controller.md
[saturation]) checked by simulation: recovery from large initial
attitude errors about random axes, for the attitude loop alone and for the full loop at hover.

Both run the real closed-loop Drake diagram at hover. "Attitude loop alone" is the same
diagram with the position gains at zero: b3d is then m g e3 / |m g e3| whatever the vehicle
does, so the attitude dynamics are exactly those of Theorem 1 (R_d constant), while the
translation drifts unobserved. The full loop keeps the (saturated) position feedback.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RotationMatrix

from drake_gnc.errors import FlightError
from drake_gnc.planning.riccati import solve_min_snap
from drake_gnc.signals import REFERENCE, TRAJECTORY_STATE, WAYPOINT_OUTPUT
from drake_gnc.sim.diagram import build_closed_loop
from drake_gnc.sim.flight import simulate
from drake_gnc.sim.verdict import FlightChecks, surroundings
from drake_gnc.systems.controller import desired_attitude, make_gains, pointing_heading

ATTITUDE_TOL_DEG = 2.0
POSITION_TOL_M = 0.05


@dataclass
class SweepCase:
    axis: np.ndarray
    angle_deg: float
    converged: bool
    final_attitude_error_deg: float
    final_position_error_m: float
    note: str = ""
    height_loss_m: float = float("nan")  # deepest fall below the hover point


def hover_trajectory(plan, duration_s, height_agl_m=None, at=None):
    """A min-snap reference holding the first way-point (or the point `at`; or the point
    `height_agl_m` above its ground) for `duration_s`."""
    p0 = np.array(plan.waypoints.position[0] if at is None else at, float)
    if height_agl_m is not None:
        p0[2] = float(plan.field.terrain.height(p0[0], p0[1])) + height_agl_m
    Y = np.zeros((3, WAYPOINT_OUTPUT.size))
    Y[:, WAYPOINT_OUTPUT.position] = p0
    x0 = np.zeros(TRAJECTORY_STATE.size)
    x0[TRAJECTORY_STATE.position] = p0
    return solve_min_snap([0.0, duration_s / 2, duration_s], Y, x0, *plan.weights)


def random_axes(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def attitude_sweep(
    plan,
    axes,
    angle_deg=170.0,
    attitude_only=True,
    use_filter=None,
    t_s=None,
    height_agl_m=None,
):
    """Simulate hover from R0 = R_d Rot(axis, angle) for each axis; one diagram for all runs.

    The rotors are the real ones (thrust in [0, rotor_max_thrust], the mixer giving up yaw,
    then roll and pitch, when it must). With `height_agl_m` the vehicle hovers that high and
    a run that touches the ground with its airframe is a crash (not converged); without it,
    at the plan's altitude with no ground check (Theorem 1's attitude dynamics alone).

    Converged: attitude error (angle of R^T R_d) under ATTITUDE_TOL_DEG at the end and, for
    the full loop, position error under POSITION_TOL_M (noise off, so the end state is the
    equilibrium's, not a noise sample's). Default span: 12 s attitude alone, 45 s full loop
    (after a 170 deg upset the vehicle is metres away and closes at max_closing_speed)."""
    if t_s is None:
        t_s = 12.0 if attitude_only else 45.0
    m = plan.mission
    # The paper's noise off; the realistic sensors keep theirs (GNSS's alone moves the end
    # state by centimetres, and a filter fed noise-free sensors is not the one that flies).
    quiet = dataclasses.replace(m.sensors, vector_noise_variance=0.0, gyro_noise_variance=0.0)
    ctrl = m.controller
    if attitude_only:  # nor the integral's force: R_d must stay constant
        ctrl = dataclasses.replace(ctrl, k_x=1e-9, k_v=1e-9, k_i=0.0)
    mission = dataclasses.replace(m, sensors=quiet, controller=ctrl)
    plan_q = dataclasses.replace(plan, mission=mission)
    ref = hover_trajectory(plan_q, t_s, height_agl_m)
    loop = build_closed_loop(plan_q, use_filter=use_filter, trajectory=ref)
    ground = surroundings(plan_q) if height_agl_m is not None else None
    checks = FlightChecks(divergence_m=1e6, surroundings=ground, ground_only=True)
    y0 = ref.derivatives([0.0])[0]
    g = make_gains(mission.vehicle, ctrl, quiet, plan_q.pointing_target(), plan_q.path.theta_rad)
    heading = (pointing_heading(g, y0), 0.0, 0.0)
    _, (b1, b2, b3), _, _ = desired_attitude(
        g, y0[REFERENCE.position], y0[REFERENCE.velocity], y0, heading, np.zeros(3)
    )
    Rd = np.column_stack([b1, b2, b3])
    out = []
    for axis in axes:
        R0 = Rd @ _rot(axis, angle_deg)
        try:
            log, _ = simulate(loop, t_final=t_s, initial_rotation=R0, checks=checks)
        except FlightError as e:
            out.append(SweepCase(axis, angle_deg, False, np.nan, np.nan, str(e)))
            continue
        R_end = Quaternion(log["quaternion_wxyz"][-1]).rotation()
        err_deg = float(np.degrees(RotationMatrix(R_end.T @ Rd).ToAngleAxis().angle()))
        pos_err = float(np.linalg.norm(log["position"][-1] - log["reference_position"][-1]))
        ok = err_deg < ATTITUDE_TOL_DEG and (attitude_only or pos_err < POSITION_TOL_M)
        drop = float(log["reference_position"][0, 2] - log["position"][:, 2].min())
        out.append(SweepCase(axis, angle_deg, ok, err_deg, pos_err, height_loss_m=drop))
    return out


def _rot(axis, angle_deg):
    from pydrake.common.eigen_geometry import AngleAxis

    return RotationMatrix(AngleAxis(np.radians(angle_deg), np.asarray(axis, float))).matrix()
