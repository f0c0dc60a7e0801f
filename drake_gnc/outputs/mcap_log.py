"""log.mcap: the flight for Foxglove and PlotJuggler (docs/logs.md), written with the `mcap`
library: one channel a group of signals, JSON messages with a JSON Schema that gives each
field's unit and frame, at the rows log.npz keeps (`log.rate`). `/pose` has Foxglove's
`foxglove.PoseInFrame` layout, so its 3-D panel draws the vehicle in the `map` frame; the
obstacles come once at the start and the verdict once at the end.

Positions are in the map frame (the CRS's coordinates for a georeferenced mission), metres;
times are the simulation's, from 0 at the start of the flight.
"""

from __future__ import annotations

import json

import numpy as np

from drake_gnc.sim.flight_log import take

# (topic, schema name, [(field, log key, unit and frame)]): a channel is written when its
# first key is in the log.
CHANNELS = [
    ("/velocity", "drake_gnc.Velocity", [
        ("velocity", "velocity", "m/s, map frame"),
        ("angular_velocity", "angular_velocity_world", "rad/s, map frame"),
    ]),
    ("/reference", "drake_gnc.Reference", [
        ("position", "reference_position", "m, map frame: the reference the controller tracked"),
        ("velocity", "reference_velocity", "m/s, map frame"),
        ("acceleration", "reference_acceleration", "m/s^2, map frame"),
    ]),
    ("/rotors", "drake_gnc.Rotors", [
        ("thrust", "rotor_thrust", "N per rotor, after the rotors' limits"),
        ("demand", "rotor_thrust_demand", "N per rotor, the mixer's demand"),
        ("total_thrust", "thrust", "N, the controller's f"),
        ("torque", "torque", "N m, body frame, the controller's tau"),
    ]),
    ("/imu", "drake_gnc.Imu", [
        ("gyro", "measured_gyro", "rad/s, body frame, measured"),
        ("b1", "measured_b1", "unit vector, body frame: the first measured direction"),
        ("b2", "measured_b2", "unit vector, body frame: the second measured direction"),
        ("specific_force", "measured_specific_force", "m/s^2, body frame, measured"),
        ("magnetic_field", "measured_magnetic_field", "body frame, measured (units of r_2)"),
    ]),
    ("/estimate", "drake_gnc.Estimate", [
        ("position", "estimated_position", "m, map frame: what the controller read"),
        ("velocity", "estimated_velocity", "m/s, map frame"),
        ("quaternion_wxyz", "estimated_quaternion_wxyz", "map from body, w first"),
    ]),
    ("/air", "drake_gnc.Air", [
        ("wind", "wind_velocity", "m/s, map frame"),
        ("drag_force", "drag_force", "N, map frame"),
    ]),
    ("/replanner", "drake_gnc.Replanner", [
        ("mode", "replanner_mode", "signals.Mode: 0 tracking, 1 avoiding, 2 merging, ..."),
        ("obstacle", "replanner_obstacle", "index of the obstacle it avoids (-1: none)"),
        ("time_shift", "replanner_time_shift_s", "s the reference is held back by"),
    ]),
]  # fmt: skip


def _schema(title, properties):
    return json.dumps(
        {"title": title, "type": "object", "properties": properties}, separators=(",", ":")
    ).encode()


TIME = {"type": "number", "description": "s since the start of the flight"}


class _Stream:
    """An open MCAP writer and the flight's times: channels and rows of JSON messages."""

    def __init__(self, writer, t_s):
        self.writer = writer
        self.t_s = t_s
        self.stamps = np.round(t_s * 1e9).astype(np.int64).tolist()

    def channel(self, topic, name, properties):
        data = _schema(name, properties)
        schema = self.writer.register_schema(name=name, encoding="jsonschema", data=data)
        return self.writer.register_channel(topic=topic, message_encoding="json", schema_id=schema)

    def rows(self, cid, columns):
        """One JSON message a row: {"t": t, name: a number or a list of numbers}, formatted
        from a template (a million rows take seconds, not a minute of dicts)."""
        parts, blocks = ['{"t":%.9g'], [self.t_s[:, None]]
        for name, v in columns.items():
            v = np.asarray(v, float).reshape(len(self.t_s), -1)
            field = ",".join(["%.12g"] * v.shape[1])
            parts.append(f',"{name}":' + (field if v.shape[1] == 1 else f"[{field}]"))
            blocks.append(v)
        template = "".join(parts) + "}"
        for stamp, row in zip(self.stamps, np.hstack(blocks).tolist(), strict=True):
            self.writer.add_message(cid, stamp, (template % tuple(row)).encode(), stamp)

    def once(self, cid, at_end, message):
        """One message, at the first row's time or the last's."""
        stamp = (self.stamps[-1] if at_end else self.stamps[0]) if self.stamps else 0
        t = (self.t_s[-1] if at_end else self.t_s[0]) if self.stamps else 0.0
        self.writer.add_message(cid, stamp, json.dumps({"t": float(t)} | message).encode(), stamp)


def write_mcap(path, log, rows, frame_origin, metrics, obstacles):
    """Write log.mcap at `path` from the flight's `log` rows `rows` (increasing), positions
    shifted to the map frame by `frame_origin`; `metrics` gives the verdict at the end and
    `obstacles` (planning.Obstacle, local frame) the obstacles at the start."""
    from mcap.writer import CompressionType, Writer

    origin = np.asarray(frame_origin, float)
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="drake_gnc")
        stream = _Stream(w, take(log, "t", rows))
        position = take(log, "position", rows) + origin
        _write_pose(stream, position, take(log, "quaternion_wxyz", rows))
        _write_tracking_error(stream, position - (take(log, "reference_position", rows) + origin))
        _write_signals(stream, log, rows, origin)
        _write_obstacles(stream, obstacles, origin)
        _write_verdict(stream, metrics)
        w.finish()


def _write_pose(stream, position, q_wxyz):
    """/pose in Foxglove's PoseInFrame layout, so its 3-D panel draws the vehicle."""
    vec3 = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}}
    pose_id = stream.channel("/pose", "foxglove.PoseInFrame", {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string", "description": "map: x east, y north, z up, m"},
        "pose": {"type": "object", "properties": {
            "position": vec3 | {"description": "m, map frame"},
            "orientation": {"type": "object", "description": "map from body (x, y, z, w)",
                            "properties": {a: {"type": "number"} for a in "xyzw"}}}},
    })  # fmt: skip
    template = (
        '{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"map","pose":{"position":'
        '{"x":%.12g,"y":%.12g,"z":%.12g},"orientation":{"x":%.12g,"y":%.12g,"z":%.12g,'
        '"w":%.12g}}}'
    )
    xyzw = q_wxyz[:, [1, 2, 3, 0]]
    for stamp, p, o in zip(stream.stamps, position.tolist(), xyzw.tolist(), strict=True):
        msg = template % (stamp // 10**9, stamp % 10**9, *p, *o)
        stream.writer.add_message(pose_id, stamp, msg.encode(), stamp)


def _write_tracking_error(stream, err):
    cid = stream.channel("/tracking_error", "drake_gnc.TrackingError", {
        "t": TIME,
        "error": {"type": "number", "description": "m: |position - reference|"},
        "error_xyz": {"type": "array", "description": "m, map frame: position - reference"},
    })  # fmt: skip
    stream.rows(cid, {"error": np.linalg.norm(err, axis=1), "error_xyz": err})


def _write_signals(stream, log, rows, origin):
    """The CHANNELS the log has, positions shifted to the map frame."""
    for topic, name, fields in CHANNELS:
        present = [(n, key, unit) for n, key, unit in fields if key in log]
        if not present:
            continue
        props = {"t": TIME} | {n: {"description": unit} for n, key, unit in present}
        cid = stream.channel(topic, name, props)
        columns = {}
        for n, key, _ in present:
            v = take(log, key, rows)
            columns[n] = v + origin if key in ("reference_position", "estimated_position") else v
        stream.rows(cid, columns)


def _write_obstacles(stream, obstacles, origin):
    cid = stream.channel("/obstacles", "drake_gnc.Obstacles", {
        "t": TIME,
        "obstacles": {"type": "array", "description": "cylinders the map does not show: "
                      "x, y (m, map frame), base z (m, the ground), radius, height (m)"},
    })  # fmt: skip
    posts = [
        {"x": ob.x + origin[0], "y": ob.y + origin[1], "base_z": ob.base + origin[2],
         "radius": ob.radius, "height": ob.height}
        for ob in obstacles
    ]  # fmt: skip
    stream.once(cid, False, {"obstacles": posts})


def _write_verdict(stream, metrics):
    cid = stream.channel("/verdict", "drake_gnc.Verdict", {
        "t": TIME,
        "mission_completed": {"type": "boolean",
                              "description": "every rule kept, the field covered"},
        "failure": {"type": ["string", "null"], "description": "why not, or null"},
        "corridor_coverage_fraction": {"type": ["number", "null"],
                                       "description": "share of the flyable corridors flown"},
        "max_position_error_m": {"type": ["number", "null"], "description": "m"},
    })  # fmt: skip
    keys = ("mission_completed", "failure", "corridor_coverage_fraction", "max_position_error_m")
    stream.once(cid, True, {k: metrics.get(k) for k in keys})
