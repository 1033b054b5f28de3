"""The record server under hostile and clumsy clients: floods, trickles, deep JSON, simultaneous clients."""

import resource
import socket
import struct
import threading
import time

import pytest

from maghand.record import wire
from maghand.record.rig import NO_DEVICES, TOKEN, read_port, server_command, start


def lower_file_limit():
    resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))


@pytest.fixture()
def server():
    proc = start(
        server_command(*NO_DEVICES, 0),
        stderr=open("/dev/null", "w"),
        preexec_fn=lower_file_limit,
    )
    port = int(read_port(proc))
    yield proc, port
    proc.terminate()
    proc.wait(timeout=60)  # a guard: under the suite's load, closing 300 idle connections outlasted 10 s


def hello(port, token=TOKEN, timeout=10):
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    conn = wire.Connection(sock)
    conn.send({"type": "hello", "version": wire.VERSION, "token": token})
    return conn, conn.receive()


def test_300_idle_connections_do_not_stop_an_honest_client(server):
    """With 256 file descriptors, 300 connections that never say hello made the server exit (EMFILE in accept)."""
    proc, port = server
    idle = []
    for _ in range(300):
        try:
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        except OSError:
            break
    conn, answer = hello(port)
    assert answer["type"] == "welcome"
    conn.send({"type": "ping", "t0": 1.0})
    assert conn.receive()["type"] == "pong"
    assert proc.poll() is None, "the server is still running"
    conn.close()
    for s in idle:
        s.close()


def test_a_trickling_hello_is_cut_off_at_the_deadline(server):
    _, port = server
    sock = socket.create_connection(("127.0.0.1", port), timeout=15)
    started = time.monotonic()
    closed_after = None
    for _ in range(12):  # one byte per second: every read succeeds, the whole hello never arrives
        try:
            sock.sendall(b"\x00")
            if sock.recv(1, socket.MSG_DONTWAIT) == b"":
                closed_after = time.monotonic() - started
                break
        except BlockingIOError:
            pass
        except OSError:
            closed_after = time.monotonic() - started
            break
        time.sleep(1.0)
    sock.close()
    assert closed_after is not None and closed_after < 8.0


def test_deeply_nested_json_hello_closes_that_connection_only(server):
    proc, port = server
    body = ("[" * 2000 + "]" * 2000).encode()  # valid JSON, nested past the parser's recursion limit
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(struct.pack("<I", len(body)) + body)
        assert sock.recv(100) == b""  # closed, nothing said
    conn, answer = hello(port)
    assert answer["type"] == "welcome" and proc.poll() is None
    conn.close()


def test_two_clients_at_the_same_moment_one_is_welcomed(server):
    _, port = server
    for _ in range(10):
        answers, conns = [], []
        barrier = threading.Barrier(2)

        def knock():
            sock = socket.create_connection(("127.0.0.1", port), timeout=10)
            conn = wire.Connection(sock)
            barrier.wait()
            conn.send({"type": "hello", "version": wire.VERSION, "token": TOKEN})
            answers.append(conn.receive()["type"])
            conns.append(conn)

        threads = [threading.Thread(target=knock) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(answers) == ["refused", "welcome"]
        for c in conns:
            c.close()
        time.sleep(0.1)  # the seat is free again before the next trial


def test_a_client_that_stops_reading_is_dropped_and_the_seat_freed():
    """An authenticated client that never reads kept every other client out ("another client is connected")."""
    proc = start(
        server_command(*NO_DEVICES, 0, "--send-timeout", "1"),
        stderr=open("/dev/null", "w"),
    )
    try:
        port = int(read_port(proc))
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", port))
        stalled.settimeout(10)
        conn = wire.Connection(stalled)
        conn.send({"type": "hello", "version": wire.VERSION, "token": TOKEN})
        assert conn.receive()["type"] == "welcome"
        _, answer = hello(port)
        assert answer["type"] == "refused"  # the seat is taken while the first client is healthy
        # Pings whose pongs are never read: the server's replies back up until its send times out.
        stalled.settimeout(0.5)
        started = time.monotonic()
        try:
            while time.monotonic() - started < 30:
                conn.send({"type": "ping", "t0": 1.0})
        except OSError:
            pass  # our own send buffer is full: the server stopped reading (it is stuck sending to us)
        assert time.monotonic() - started < 30, "the server kept reading: nothing stalled"
        deadline = time.monotonic() + 20
        answer = {"type": "refused"}
        while answer["type"] != "welcome" and time.monotonic() < deadline:
            time.sleep(0.5)
            other, answer = hello(port)
            other.close()
        assert answer["type"] == "welcome", "the stalled client still holds the seat"
        assert proc.poll() is None
        stalled.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_token_that_is_no_utf8_string_is_refused_and_counted(server):
    proc, port = server
    assert not wire.token_matches("\ud800", TOKEN) and not wire.token_matches(12, TOKEN)
    assert wire.token_matches(TOKEN, TOKEN)
    conn, answer = hello(port, token="\ud800")  # JSON carries a lone surrogate; UTF-8 cannot encode it
    assert answer == {"type": "refused", "reason": "bad token"}
    conn.close()
    conn, answer = hello(port)
    assert answer["type"] == "welcome" and proc.poll() is None
    conn.close()
