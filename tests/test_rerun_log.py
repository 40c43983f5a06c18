"""RerunLog: where the machine goes (it follows the vessel pose), and where --serve listens (localhost)."""

import socket

import numpy as np
import pytest

pytest.importorskip("rerun")
from tsm_monitor.rerun_log import RerunLog
from tsm_msgs_py import convert


class _Rec:
    """Stands in for a rerun RecordingStream: keeps what was logged, by entity path."""

    def __init__(self):
        self.logged = {}

    def log(self, path, *archetypes, static=False):
        self.logged.setdefault(path, []).append(archetypes)

    def set_time(self, *args, **kwargs):
        pass


def _log_markers(frame_id):
    rlog = RerunLog(levels=2)
    rlog.rec = _Rec()
    markers = convert.machine_markers([0.8] * 2, [0.05, 0.25], 0.2, 0.1, [0.0, np.pi], 0.1, 0.06, frame_id=frame_id)
    rlog.log_markers(0.0, markers)
    return rlog.rec.logged


def test_markers_in_the_vessel_frame_follow_the_pose():
    """The sim node's markers are in the vessel frame: they go under /world/pose, whose transform is the
    vessel pose, so rerun moves the machine with it. Markers in world stay under /world/machine."""
    logged = _log_markers("vessel")
    assert set(logged) == {"/world/pose/machine/rings", "/world/pose/machine/outlets"}
    assert set(_log_markers("line1/vessel")) == {"/world/pose/machine/rings", "/world/pose/machine/outlets"}
    assert set(_log_markers("world")) == {"/world/machine/rings", "/world/machine/outlets"}


def _listening_addresses(port):
    """Local IPv4 addresses with a socket listening on ``port`` (from /proc/net/tcp)."""
    out = set()
    with open("/proc/net/tcp") as fh:
        next(fh)
        for line in fh:
            local, state = line.split()[1], line.split()[3]
            ip_hex, port_hex = local.split(":")
            if int(port_hex, 16) == port and state == "0A":  # 0A = LISTEN
                out.add(socket.inet_ntoa(bytes.fromhex(ip_hex)[::-1]))
    return out


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_binds_localhost_unless_an_address_is_named():
    port = _free_port()
    rlog = RerunLog(serve=True, serve_port=port, levels=2)
    try:
        assert _listening_addresses(port) == {"127.0.0.1"}
    finally:
        rlog.close()
