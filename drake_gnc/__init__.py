"""drake_gnc: guidance, navigation and control of a vineyard-covering quadrotor in Drake.

The pipeline follows Mokrane et al., Sensors 22 (2022) 8865, one module a stage:
terrain (maps) -> coverage (ISOA) -> waypoints -> riccati (min-snap LQR) -> replanner (APF)
-> controller (vector-measurement SE(3)) -> plant + sensors -> diagram -> report.
"""

__version__ = "0.1.0"
