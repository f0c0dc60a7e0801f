"""The reference source of the diagram: Drake's C++ `TrajectorySource` over the global
trajectory's exact polynomials (planning.trajectory).
"""

from __future__ import annotations

from pydrake.systems.primitives import TrajectorySource

from drake_gnc.planning.riccati import MinSnapTrajectory
from drake_gnc.planning.trajectory import PiecewiseReference


def make_reference_source(reference):
    """Drake's C++ TrajectorySource over the exact polynomials of `reference` (a
    PiecewiseReference, or a MinSnapTrajectory to take one from).

    Output port `y0` (signals.REFERENCE): reference position (m), velocity (m/s),
    acceleration (m/s^2), jerk (m/s^3) and snap (m/s^4), map frame, at the context's time;
    held at its last values past the last way-point (the flight ends there). One 15-row
    polynomial per interval: cheaper to evaluate than a trajectory and its four derivative
    trajectories."""
    if isinstance(reference, MinSnapTrajectory):
        reference = PiecewiseReference.from_trajectory(reference)
    src = TrajectorySource(reference.to_drake())
    src.set_name("reference")
    return src
