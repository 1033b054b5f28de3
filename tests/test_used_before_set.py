"""Objects used before what they need is set refuse with an error that says what is missing (the checks that
narrow the optional attributes for mypy), and work once it is set."""

import numpy as np
import pytest

from maghand.pose import FINGER_SLICE


def test_a_serial_link_read_before_open_names_the_missing_open():
    from maghand.io.serial_link import SerialLink

    link = SerialLink("loop://")
    with pytest.raises(RuntimeError, match=r"loop://: read before the port was opened \(call open\(\) first\)"):
        link.read()
    assert link.open(lambda: False)
    assert link.read() == b""  # open: a read with nothing sent waits out the timeout and returns no bytes
    link.close()


def test_a_tracked_leap_frame_needs_its_angles_or_bones():
    from maghand.forward.hand import HandModel
    from maghand.record import leap

    with pytest.raises(ValueError, match="unity-format Leap frame needs its finger angles"):
        leap.encode_frame(1, 0, "right", True, "unity")
    with pytest.raises(ValueError, match="leapc-format Leap frame needs its palm and bone rotations"):
        leap.encode_frame(1, 0, "right", True, "leapc", palm=np.array([0.0, 0.0, 0.0, 1.0]))
    hand = HandModel("right")
    pose = np.zeros((1, 32))
    pose[0, 6] = 1.0
    palm, bones = leap.bones_from_pose(pose, hand)
    frame = leap.decode_frame(leap.encode_frame(2, 0, "right", True, "leapc", palm=palm[0], bones=bones[0]), hand)
    assert frame.tracked and frame.finger_angles_deg is not None
    unity = leap.encode_frame(3, 0, "right", True, "unity", angles_deg=pose[0, FINGER_SLICE])
    assert leap.decode_frame(unity, hand).tracked
    assert not leap.decode_frame(leap.encode_frame(4, 0, "right", False, "leapc"), hand).tracked  # lost: none


def test_a_record_server_without_its_token_refuses_to_start():
    from maghand.record.server import RecordServer, ServerSettings

    with pytest.raises(ValueError, match=r"needs its shared token \(settings.token; main resolves one\)"):
        RecordServer(ServerSettings(im3d="loop://"))
    assert RecordServer(ServerSettings(im3d="loop://", token="t")).token == "t"


class Rows:
    """A recording writer that keeps the appended rows."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def append(self, **columns) -> None:
        self.rows.append(columns)


def test_the_record_client_writes_only_into_an_open_recording_and_with_its_lsl_buffer():
    from maghand.record.client import ClientSettings, RecordClient

    client = RecordClient(ClientSettings(out="unused.h5"))
    frame = (1.0, 7, 5.0, np.zeros((7, 32)))
    client.write([])  # nothing to write: nothing needed
    with pytest.raises(RuntimeError, match=r"only once run\(\) has opened the recording"):
        client.write([frame])
    client.writer = writer = Rows()
    client.offset.add(0.0, 0.0, 0.0)
    for t in (0.5, 1.5):
        client.optitrack.append(t, [0.0] * 6 + [1.0], True)
        client.leap.append(t, np.zeros(25), True)
    client.write([frame])
    assert len(writer.rows) == 1 and writer.rows[0]["sequence"] == 7
    client.lsl = object()  # an LSL source set without the buffer of its samples
    with pytest.raises(RuntimeError, match="LSL source has no sample buffer"):
        client.write([(1.1, 8, 5.1, np.zeros((7, 32)))])


def test_the_im3d_emulator_needs_its_start_and_a_port():
    from maghand.record.emulators import EmulatorSettings, run_im3d, session_start

    with pytest.raises(ValueError, match=r"start_at is not set \(main sets it"):
        session_start(EmulatorSettings("im3d", socket=0))
    assert session_start(EmulatorSettings("im3d", start_at=12.5)) == 12.5
    with pytest.raises(ValueError, match=r"a pseudo-terminal \(pty\) or a socket port: neither is set"):
        run_im3d(EmulatorSettings("im3d", start_at=12.5), None, np.random.default_rng(0))
