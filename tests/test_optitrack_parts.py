"""OptiTrack's pure parts (maghand.record.optitrack): Motive's world against the array frame, and the NatNet
messages the emulator writes by hand read back by the maintained ``natnet`` client's own parsers (an independent
reader of the same layout)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from natnet.data_frame import DataFrame
from natnet.packet_buffer import PacketBuffer
from natnet.server_info import ServerInfo
from natnet.version import Version
from scipy.spatial.transform import Rotation

from maghand.record import optitrack
from maghand.record.optitrack import MotiveFrame


def test_motives_y_up_world_is_the_arrays_x_minus_z_y():
    """Y-up: Motive's X is the array's x, its -Z the array's y, its Y (up) the array's z; Z-up: the same axes."""
    pos, _ = MotiveFrame("y").to_array(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pos, [[1.0, -3.0, 2.0]])
    pos, _ = MotiveFrame("z").to_array(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(pos, [[1.0, 2.0, 3.0]])
    pos, _ = MotiveFrame("z", origin_m=(0.5, 0.0, -1.0)).to_array(np.array([1.0, 2.0, 3.0]), np.array([0, 0, 0, 1.0]))
    np.testing.assert_allclose(pos, [[0.5, 2.0, 4.0]])  # the array's origin taken off, in Motive coordinates


def test_a_turn_about_motives_up_axis_is_a_turn_about_the_arrays_z():
    about_up = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_quat()  # 0.3 rad about Motive's Y (up)
    _, quat = MotiveFrame("y").to_array(np.zeros(3), about_up)
    np.testing.assert_allclose(Rotation.from_quat(quat[0]).as_rotvec(), [0.0, 0.0, 0.3], atol=1e-12)
    assert quat[0, 3] >= 0  # canonical: w >= 0


@pytest.mark.parametrize("up", ["y", "z"])
def test_from_array_inverts_to_array(up):
    frame = MotiveFrame(up, origin_m=(0.1, -0.2, 0.3))
    rng = np.random.default_rng(up == "y")
    pos, quat = rng.normal(0, 0.1, (5, 3)), Rotation.random(5, random_state=3).as_quat()
    motive_pos, motive_quat = frame.from_array(pos, quat)
    back_pos, back_quat = frame.to_array(motive_pos, motive_quat)
    np.testing.assert_allclose(back_pos, pos, atol=1e-12)
    angle = (Rotation.from_quat(back_quat).inv() * Rotation.from_quat(quat)).magnitude()
    assert np.max(angle) < 1e-9


def test_an_up_axis_other_than_y_or_z_is_refused():
    with pytest.raises(ValueError, match="Motive up axis must be 'y' or 'z', got 'x'"):
        MotiveFrame("x").axes


@pytest.mark.parametrize("valid", [True, False])
def test_a_frame_written_by_hand_reads_back_through_natnets_own_parser(valid):
    message = optitrack.pack_frame(
        42, 12.5, 3, [0.01, 0.2, -0.03], [0.1, 0.2, 0.3, 0.927], valid, clock_ticks=99, marker_error_m=0.0004
    )
    message_id, size = struct.unpack_from("<HH", message)
    assert message_id == optitrack.NAT_FRAMEOFDATA and size == len(message) - 4
    frame = DataFrame.read_from_buffer(PacketBuffer(message[4:]), Version(4, 1))
    assert frame.prefix.frame_number == 42
    (body,) = frame.rigid_bodies
    assert body.id_num == 3 and body.tracking_valid is valid
    np.testing.assert_allclose(body.pos, [0.01, 0.2, -0.03], rtol=1e-7)
    np.testing.assert_allclose(body.rot, [0.1, 0.2, 0.3, 0.927], rtol=1e-7)
    assert body.marker_error == pytest.approx(0.0004, rel=1e-6)
    assert frame.suffix.timestamp == 12.5 and frame.suffix.timecode == 0 and frame.suffix.timecode_sub == 0
    assert frame.suffix.stamp_camera_mid_exposure == frame.suffix.stamp_data_received == 99
    assert frame.suffix.stamp_transmit == 99
    assert frame.marker_sets == () and frame.skeletons == () and frame.labeled_markers == ()


def test_a_frames_bytes_are_natnet_4_1s_layout_field_by_field():
    """Unpacked by the NatNet 4.1 layout of OptiTrack's own NatNetClient.py (natnet's parser stops reading at the
    suffix's params and never checks a section's byte size): every empty section is a count 0 of size 0, the rigid
    body's section size is its 38 bytes, and the suffix ends in the precision time stamp (whole seconds, fraction
    0), params 0 (not recording, models unchanged) and the end-of-data tag 0."""
    message = optitrack.pack_frame(7, 13.75, 2, [0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0], True, clock_ticks=5)
    offset = 4
    (frame_number,) = struct.unpack_from("<I", message, offset)
    offset += 4
    sections = []
    for _ in range(8):  # marker sets, legacy markers, rigid bodies, skeletons, assets, labelled, plates, devices
        count, size = struct.unpack_from("<II", message, offset)
        offset += 8 + size
        sections.append((count, size))
    assert frame_number == 7 and sections == [(0, 0), (0, 0), (1, 38), (0, 0), (0, 0), (0, 0), (0, 0), (0, 0)]
    suffix = struct.unpack_from("<IIdQQQIIHi", message, offset)
    assert suffix == (0, 0, 13.75, 5, 5, 5, 13, 0, 0, 0) and offset + struct.calcsize("<IIdQQQIIHi") == len(message)


def test_the_server_info_written_by_hand_reads_back_through_natnets_own_parser():
    message = optitrack.pack_server_info("a Motive", data_port=1600, clock_frequency_hz=12_345)
    message_id, size = struct.unpack_from("<HH", message)
    assert message_id == optitrack.NAT_SERVERINFO and size == len(message) - 4
    info = ServerInfo.read_from_buffer(PacketBuffer(message[4:]), None)
    assert info.application_name == "a Motive"
    assert str(info.server_version) == "3.1.0.0" and str(info.nat_net_protocol_version) == "4.1.0.0"
    clock, port, multicast, address = struct.unpack_from("<QHB4s", message, 4 + 256 + 8)
    assert (clock, port, multicast, tuple(address)) == (12_345, 1600, 0, (239, 255, 42, 99))
    long_name = optitrack.pack_server_info("x" * 300)
    assert ServerInfo.read_from_buffer(PacketBuffer(long_name[4:]), None).application_name == "x" * 255
    assert len(long_name) == len(message)  # the name's field is 256 bytes whatever the name


def test_a_client_request_is_its_id_when_its_size_is_the_rest_of_the_datagram():
    assert optitrack.parse_request(struct.pack("<HH", optitrack.NAT_CONNECT, 0)) == optitrack.NAT_CONNECT
    assert optitrack.parse_request(struct.pack("<HH", optitrack.NAT_KEEPALIVE, 3) + b"abc") == optitrack.NAT_KEEPALIVE
    assert optitrack.parse_request(struct.pack("<HH", optitrack.NAT_CONNECT, 4) + b"abc") is None
    assert optitrack.parse_request(struct.pack("<HH", optitrack.NAT_CONNECT, 2) + b"abc") is None
    assert optitrack.parse_request(b"\x00\x00\x00") is None


def test_a_frame_without_the_palm_is_an_invalid_sample_of_its_time_frame_and_arrival_each_counted():
    from types import SimpleNamespace

    from tests.test_edges_record import natnet_frame, natnet_source

    source = natnet_source([SimpleNamespace(stamped=True, read_count=1, last_arrival=1.25)])
    other = SimpleNamespace(id_num=2, pos=(0.0, 0.0, 0.1), rot=(0.0, 0.0, 0.0, 1.0), tracking_valid=True)
    source._on_frame(natnet_frame(other))
    source._on_frame(natnet_frame())
    first, second = source.read(0.0)
    assert source.counters["missing_body"] == 2
    for sample in (first, second):
        assert (sample.device_time_s, sample.frame_number, sample.valid, sample.arrival_s) == (3.5, 42, False, 1.25)
        assert sample.position_m.shape == (3,) and np.isnan(sample.position_m).all()
        assert sample.quat_xyzw.shape == (4,) and np.isnan(sample.quat_xyzw).all()


def test_reads_count_every_sample_they_return_and_wait_at_most_their_timeout():
    import threading
    from types import SimpleNamespace

    from tests.test_edges_record import natnet_frame, natnet_source

    source = natnet_source([SimpleNamespace(stamped=True, read_count=1, last_arrival=1.0)])
    body = SimpleNamespace(id_num=1, pos=(0.0, 0.0, 0.1), rot=(0.0, 0.0, 0.0, 1.0), tracking_valid=True)
    for _ in range(3):
        source._on_frame(natnet_frame(body))
    assert len(source.read(0.0)) == 3
    source._on_frame(natnet_frame(body))
    assert len(source.read(0.0)) == 1 and source.counters["frames"] == 4
    got: list = []
    reader = threading.Thread(target=lambda: got.append(source.read(0.05)), daemon=True)
    reader.start()
    reader.join(30.0)
    assert not reader.is_alive() and got == [[]] and source.counters["frames"] == 4  # nothing came: none counted


def test_the_emulators_defaults_name_it_and_stamp_nothing():
    """Unless told: the server names itself the maghand Motive emulator with a 10 MHz clock on port 1511, and a
    frame carries no clock ticks and a 0.2 mm marker error."""
    info = optitrack.pack_server_info()
    assert ServerInfo.read_from_buffer(PacketBuffer(info[4:]), None).application_name == "maghand Motive emulator"
    assert struct.unpack_from("<QH", info, 4 + 256 + 8) == (10_000_000, 1511)
    frame = DataFrame.read_from_buffer(
        PacketBuffer(optitrack.pack_frame(1, 0.5, 1, [0, 0, 0], [0, 0, 0, 1], True)[4:]), Version(4, 1)
    )
    assert frame.suffix.stamp_camera_mid_exposure == 0 and frame.suffix.stamp_transmit == 0
    assert frame.rigid_bodies[0].marker_error == pytest.approx(0.0002, rel=1e-6)


def test_a_tracked_palms_sample_is_its_pose_in_the_array_frame():
    from types import SimpleNamespace

    from tests.test_edges_record import natnet_frame, natnet_source

    source = natnet_source([SimpleNamespace(stamped=True, read_count=1, last_arrival=1.0)])
    rot = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_quat()
    body = SimpleNamespace(id_num=1, pos=(0.01, 0.02, 0.1), rot=tuple(rot), tracking_valid=True)
    source._on_frame(natnet_frame(body))
    (sample,) = source.read(0.0)
    pos, quat = MotiveFrame("z").to_array(np.array(body.pos), rot)
    assert sample.valid
    np.testing.assert_allclose(sample.position_m, pos[0])
    np.testing.assert_allclose(sample.quat_xyzw, quat[0])
