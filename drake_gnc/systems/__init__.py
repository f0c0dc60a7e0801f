"""systems: the Drake LeafSystems of the closed loop, each a thin wrapper round its math.

Owns the reference source (`reference`), the re-planner's system and the ideal range sensor
(`replanner`), the vector-measurement SE(3) controller and its mixer (`controller`), the
quadrotor plant (`plant`), the IMU, inertial sensors and GNSS (`sensors`), the error-state EKF
the controller runs (`estimator`), the lidar and perception (`perception`) and the air
(`wind`). Ports are named, with units and frames in their docstrings; layouts in `signals`.

May import: `planning`, `world`, `config` and the floors below.
"""
