"""The recorder's wire format (maghand.record.wire) on its own, against the format it documents: a 4-byte
little-endian length and that many bytes of JSON with a type; voltages as base64 of little-endian float32; the
token compared in constant time; a connection over a socket pair. No server, no emulator: each test runs in
milliseconds."""

from __future__ import annotations

import base64
import io
import json
import socket
import struct
import threading

import numpy as np
import pytest

from maghand.record import wire
from maghand.record.wire import WireError


def test_a_message_is_its_compact_json_after_its_length_in_four_little_endian_bytes():
    data = wire.encode({"type": "ping", "t0": 1.5})
    body = b'{"type":"ping","t0":1.5}'
    assert data == struct.pack("<I", len(body)) + body
    assert wire.read_message(io.BytesIO(data)) == {"type": "ping", "t0": 1.5}


def test_messages_are_read_one_after_another_and_none_at_a_clean_end():
    stream = io.BytesIO(wire.encode({"type": "a"}) + wire.encode({"type": "b", "n": [1, 2]}))
    assert wire.read_message(stream) == {"type": "a"}
    assert wire.read_message(stream) == {"type": "b", "n": [1, 2]}
    assert wire.read_message(stream) is None


def test_a_message_of_exactly_the_limit_is_read_and_one_byte_more_refused_before_its_body_is_read():
    bare = json.dumps({"type": "x", "pad": ""}).encode()
    body = json.dumps({"type": "x", "pad": "p" * (100 - len(bare))}).encode()  # padded to 100 bytes
    assert len(body) == 100
    framed = struct.pack("<I", 100) + body
    assert wire.read_message(io.BytesIO(framed), limit=100)["type"] == "x"
    stream = io.BytesIO(framed)
    with pytest.raises(WireError, match=r"message of 100 bytes announced \(limit 99\): not a maghand recorder stream"):
        wire.read_message(stream, limit=99)
    assert stream.tell() == 4  # only the header was read
    assert wire.MAX_MESSAGE == 1 << 20 and wire.MAX_HELLO == 4096


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (b"\x05\x00", r"connection closed inside a message \(2 of 4 bytes\)"),
        (struct.pack("<I", 10), "connection closed after a message header$"),
        (struct.pack("<I", 10) + b'{"type":', r"connection closed inside a message \(8 of 10 bytes\)"),
        (struct.pack("<I", 3) + b"\xff\xfe\xfd", "message is not JSON"),
        (struct.pack("<I", 3) + b"{{{", "message is not JSON"),
        (struct.pack("<I", 2) + b"[]", "message without a 'type'$"),
        (struct.pack("<I", 13) + b'{"kind":"ok"}', "message without a 'type'$"),
    ],
)
def test_what_is_not_a_message_is_refused_saying_why(data, words):
    with pytest.raises(WireError, match=f"^{words}"):
        wire.read_message(io.BytesIO(data))


def test_a_message_nested_too_deeply_for_the_parser_is_refused():
    body = b"[" * 100_000 + b"]" * 100_000
    with pytest.raises(WireError, match="^message nested too deeply$"):
        wire.read_message(io.BytesIO(struct.pack("<I", len(body)) + body), limit=len(body))


def test_voltages_travel_as_base64_of_little_endian_float32_and_come_back_as_they_went():
    volts = np.random.default_rng(0).normal(0, 1e-3, (7, 32))
    text = wire.pack_voltages(volts)
    assert base64.b64decode(text) == volts.astype("<f4").tobytes()
    back = wire.unpack_voltages(text, 7)
    assert back.shape == (7, 32) and back.dtype == np.dtype("<f4")
    np.testing.assert_array_equal(back, volts.astype(np.float32))
    np.testing.assert_array_equal(
        wire.unpack_voltages(wire.pack_voltages(volts[:2, :8]), 2, 8), volts[:2, :8].astype("<f4")
    )


def test_voltages_of_another_size_are_refused_naming_both():
    with pytest.raises(WireError, match=r"voltages of 896 bytes, expected 14 x 32 float32"):
        wire.unpack_voltages(wire.pack_voltages(np.zeros((7, 32))), 14)


@pytest.mark.parametrize(
    ("given", "matches"),
    [
        ("s3cret", True),
        ("s3cre", False),
        ("s3cret ", False),
        ("", False),
        (None, False),
        (12, False),
        (b"s3cret", False),
    ],
)
def test_only_the_shared_token_itself_matches(given, matches):
    assert wire.token_matches(given, "s3cret") is matches


def test_a_connection_sends_and_receives_whole_messages_and_close_wakes_a_blocked_reader():
    ours, theirs = socket.socketpair()
    sender, receiver = wire.Connection(ours), wire.Connection(theirs)
    sender.send({"type": "hello", "version": wire.VERSION, "token": "t"})
    assert receiver.receive() == {"type": "hello", "version": 1, "token": "t"}
    got: list = []
    reader = threading.Thread(target=lambda: got.append(receiver.receive()), daemon=True)
    reader.start()
    receiver.close()  # shuts the socket down: the blocked receive returns (end of stream) or raises
    reader.join(10.0)
    assert not reader.is_alive()
    receiver.close()  # twice: nothing raised
    sender.close()


def test_a_tcp_connection_sends_small_messages_at_once():
    server = socket.create_server(("127.0.0.1", 0))
    try:
        client = socket.create_connection(server.getsockname())
        accepted, _ = server.accept()
        conn = wire.Connection(client)
        assert client.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        conn.send({"type": "ping", "t0": 0.0})
        assert wire.Connection(accepted).receive() == {"type": "ping", "t0": 0.0}
        conn.close()
        accepted.close()
    finally:
        server.close()


def test_a_connection_sends_from_several_threads_without_interleaving():
    ours, theirs = socket.socketpair()
    sender, receiver = wire.Connection(ours), wire.Connection(theirs)
    big = "x" * 200_000  # larger than a socket buffer: sendall writes it in pieces

    def send_many(k):
        for _ in range(5):
            sender.send({"type": "im3d", "k": k, "pad": big})

    threads = [threading.Thread(target=send_many, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    messages = [receiver.receive() for _ in range(15)]
    for t in threads:
        t.join(10.0)
    assert sorted(m["k"] for m in messages) == [0] * 5 + [1] * 5 + [2] * 5
    assert all(m["pad"] == big for m in messages)
    sender.close()
    receiver.close()


def test_a_connection_receives_within_the_limit_it_is_given():
    ours, theirs = socket.socketpair()
    sender, receiver = wire.Connection(ours), wire.Connection(theirs)
    sender.send({"type": "hello", "token": "x" * 5000})
    with pytest.raises(WireError, match=r"limit 4096"):
        receiver.receive(wire.MAX_HELLO)
    sender.close()
    receiver.close()
