"""planning: from the field to the trajectory the vehicle tracks, and the re-planner's math.

Owns the coverage path by ISOA (`isoa`), the timed way-points (`waypoints`), the Riccati
minimum-snap generator (`riccati`) and its exact piecewise polynomials (`trajectory`),
battery sorties (`sorties`), the offline pipeline that runs them (`plan`), and the improved
APF re-planner as pure functions on an immutable state (`replanner`).

May import: `world`, `config` and the floors below; no Drake system.
"""
