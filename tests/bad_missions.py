"""mission.yaml values that must be refused, with the key the one-line error names: one
table for the in-process checks (test_config) and the command's exit 2 (test_cli)."""

BASE = "map: ogm.yaml\ndem: dem.tif\n"

BAD_VALUES = [
    ("map: [ogm.yaml\n", "line 2"),
    (BASE + "altitude_agl: high\n", "altitude_agl"),
    (BASE + "altitude_agl: -2\n", "altitude_agl"),
    (BASE + "cruise_speed: 0\n", "cruise_speed"),
    (BASE + "colour: red\n", "colour"),
    (BASE + "trajectory: {s_velocity: -1}\n", "trajectory.s_velocity"),
    (BASE + "seed: 1.5\n", "seed"),
    ("dem: dem.tif\n", "map"),
    (BASE + "obstacles: [{x: 1, y: 2, radius: -0.3, height: 2}]\n", "obstacles[0].radius"),
    (BASE + "obstacles: [{x: 1, y: 2, height: 2}]\n", "obstacles[0].radius"),
    (BASE + "vehicle: {motor_time_constant: 0.0001}\n", "vehicle.motor_time_constant"),
    (BASE + "log: {rate: 0}\n", "log.rate"),
    (BASE + "log: {rate: fast}\n", "log.rate"),
    (BASE + "log: {rates: 50}\n", "log.rates"),
    (BASE + "verdict: {min_coverage: 1.01}\n", "verdict.min_coverage"),
    (BASE + "export: {max_items: 9}\n", "export.max_items"),
    (BASE + "export: {max_items: 65536}\n", "export.max_items"),
    (BASE + "export: {altitude_reference: sea}\n", "export.altitude_reference"),
    (BASE + "replanner: {detour: maybe}\n", "replanner.detour"),
]
