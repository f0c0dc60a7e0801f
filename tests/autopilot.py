"""A small fake autopilot for the export tests: it speaks MAVLink 2 over UDP with pymavlink,
sends heartbeats as a PX4 quadrotor, and takes a mission upload (the MAVLink mission
protocol: MISSION_COUNT, then MISSION_REQUEST_INT / MISSION_ITEM_INT for each item, then
MISSION_ACK), keeping the items it was sent."""

import os
import socket
import threading
import time

os.environ["MAVLINK20"] = "1"  # MAVSDK speaks MAVLink 2: the dialect must parse it

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("common")
MAV = mavutil.mavlink


def free_udp_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeAutopilot:
    """Sends to the ground station listening on 127.0.0.1:`port`; `items` (seq -> the
    MISSION_ITEM_INT message) is the last mission uploaded, `uploaded` set once it is acked."""

    def __init__(self, port):
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=1, source_component=1
        )
        self.items = {}
        self.uploaded, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()

    def _serve(self):
        mav, last_beat, count, peer = self.conn.mav, 0.0, None, (0, 0)
        while not self._stop.is_set():
            if time.monotonic() - last_beat > 0.2:
                mav.heartbeat_send(
                    MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, MAV.MAV_STATE_STANDBY
                )
                last_beat = time.monotonic()
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "MISSION_COUNT" and msg.mission_type == MAV.MAV_MISSION_TYPE_MISSION:
                count, peer, self.items = (
                    msg.count,
                    (msg.get_srcSystem(), msg.get_srcComponent()),
                    {},
                )
                self.uploaded.clear()
                mav.mission_request_int_send(*peer, 0, MAV.MAV_MISSION_TYPE_MISSION)
            elif kind == "MISSION_ITEM_INT" and count is not None:
                self.items[msg.seq] = msg
                if msg.seq + 1 < count:
                    mav.mission_request_int_send(*peer, msg.seq + 1, MAV.MAV_MISSION_TYPE_MISSION)
                else:
                    mav.mission_ack_send(
                        *peer, MAV.MAV_MISSION_ACCEPTED, MAV.MAV_MISSION_TYPE_MISSION
                    )
                    count = None
                    self.uploaded.set()
