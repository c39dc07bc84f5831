"""Status events reach the ground station at their severity, and the boot calibration is
reported as CALIBRATION_RUNNING (two bugs of the single-class endpoint)."""

from pymavlink.dialects.v20 import common as mavlink

from firmware_app.app import AppStatus, build_param_table
from firmware_app.events import Severity, StatusEvent
from firmware_app.telemetry.links import MemoryTransport
from firmware_app.telemetry.mavlink_gimbal import COMP_ID, MavlinkGimbal
from tests.telemetry.test_mavlink_protocol import Peer, run

CAL = mavlink.GIMBAL_DEVICE_ERROR_FLAGS_CALIBRATION_RUNNING


def test_calibration_running_is_flagged_while_the_boot_gyro_calibration_holds():
    """AppStatus.calibrating is what the attitude status reports: set while the servos
    hold still for the gyro offset, clear once it has been removed."""
    p = Peer()
    summ, _ = run(p, 4.0, scenario="hover")
    done_at = None
    att = p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS")
    texts = p.timed("STATUSTEXT")
    for t, m in texts:
        if "gyro offset" in m.text:
            done_at = t
    assert done_at is not None, [m.text for _, m in texts]
    during = [m.failure_flags & CAL for t, m in att if t < done_at - 50_000_000]
    after = [m.failure_flags & CAL for t, m in att if t > done_at + 100_000_000]
    assert during and all(during)
    assert after and not any(after)


class _App:
    def __init__(self):
        self.params = build_param_table()
        self.status = AppStatus()
        self.setpoint = (0.0, 0.0)
        self.last_gyro = (0.0, 0.0, 0.0)

    def emit(self, kind, severity, text, origin="app"):
        self.status.events.append(StatusEvent(0, kind, severity, text, origin))

    def command(self, mode, r, p, src):
        self.setpoint = (r, p)

    def save_params(self):
        return None


def _statustexts(end, mav):
    data = end.read(1 << 20)
    return [m for m in mav.parse_buffer(data) or [] if m.get_type() == "STATUSTEXT"]


def test_app_events_queued_before_an_endpoint_status_are_all_sent_at_their_severity():
    """Two app events, then in the same tick a request that the endpoint answers with a
    STATUSTEXT of its own (an unknown parameter): all three reach the peer, once each."""
    app = _App()
    gimbal_end, end = MemoryTransport.pair()
    g = MavlinkGimbal(gimbal_end, app)
    peer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    g.tick(0)
    _statustexts(end, peer)
    app.emit("servo", Severity.ERROR, "servo pitch: hardware error")
    app.emit("camera", Severity.WARNING, "camera: frozen")
    req = peer.param_request_read_encode(1, COMP_ID, b"NO_SUCH_PARAM", -1)
    end.write(req.pack(peer))
    g.tick(20_000_000)
    got = [(m.severity, m.text) for m in _statustexts(end, peer)]
    assert sorted(got) == sorted(
        [
            (mavlink.MAV_SEVERITY_ERROR, "servo pitch: hardware error"),
            (mavlink.MAV_SEVERITY_WARNING, "camera: frozen"),
            (mavlink.MAV_SEVERITY_WARNING, "unknown parameter NO_SUCH_PARAM"),
        ]
    )
    g.tick(40_000_000)
    assert _statustexts(end, peer) == []  # nothing twice
