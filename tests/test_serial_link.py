"""The serial link's open, read and close on both sides of each decision: a reason a user can act on for each
failed open, waiting for the port or giving up, one warning per new reason, draining what is waiting, and
pyserial's URL handlers read whole (their in_waiting is not a byte count)."""

from __future__ import annotations

import errno
import logging

import pytest
import serial

from maghand.io import serial_link
from maghand.io.serial_link import SerialLink, describe_open_error


@pytest.mark.parametrize(
    ("err", "reason"),
    [
        (OSError(errno.ENOENT, "whatever"), "no such port (is the device plugged in? check the path)"),
        (serial.SerialException("[Errno 2] No such file or directory: '/dev/x'"), "no such port"),
        (serial.SerialException("could not open port /dev/x: [Errno 2] gone"), "no such port"),
        (OSError(errno.EACCES, "whatever"), "permission denied (add your user to the 'dialout' group"),
        (serial.SerialException("[Errno 13] Permission denied: '/dev/x'"), "permission denied"),
        (serial.SerialException("could not open port: [Errno 13] locked"), "permission denied"),
        (serial.SerialException("Permission denied: '/dev/ttyUSB0'"), "permission denied"),
        (OSError(errno.EBUSY, "whatever"), "the port is busy (another program has it open)"),
        (serial.SerialException("Device or resource BUSY"), "the port is busy"),
        (serial.SerialException("could not open port: [Errno 16] in use"), "the port is busy"),
    ],
)
def test_each_failed_open_a_user_can_act_on_is_named(err, reason):
    assert describe_open_error(err).startswith(reason)


@pytest.mark.parametrize(
    "err",
    [
        serial.SerialException("could not open port /dev/x: [Errno 5] Input/output error"),  # "could not open" alone
        serial.SerialException("[Errno 22] No such fil"),
        OSError(errno.EIO, "Input/output error"),
        ValueError("baudrate not supported"),
    ],
)
def test_another_failed_open_keeps_pyserials_own_words(err):
    assert describe_open_error(err) == str(err)


def test_the_three_reasons_are_told_apart_by_errno_alone():
    """An errno decides before the text: a bare OSError with each number and no telling words."""
    reasons = [describe_open_error(OSError(n, "x")) for n in (errno.ENOENT, errno.EACCES, errno.EBUSY)]
    assert [r.split(" ")[0] for r in reasons] == ["no", "permission", "the"]
    assert len(set(reasons)) == 3


class _Port:
    """A stand-in pyserial port: ``data`` is what the device sent; ``in_waiting`` what a real port reports."""

    def __init__(self, data: bytes, in_waiting: int | None = None, close_fails: bool = False) -> None:
        self.data, self.timeout, self.close_fails = bytearray(data), 0.05, close_fails
        self.reported = in_waiting
        self.reads: list[tuple[int, float | None]] = []
        self.closed = False

    @property
    def in_waiting(self) -> int:
        return len(self.data) if self.reported is None else self.reported

    def read(self, size: int = 1) -> bytes:
        self.reads.append((size, self.timeout))
        out = bytes(self.data[:size])
        del self.data[:size]
        return out

    def close(self) -> None:
        self.closed = True
        if self.close_fails:
            raise OSError(errno.EIO, "device vanished")


def test_a_device_port_reads_the_first_byte_then_what_is_waiting():
    link = SerialLink("/dev/ttyX")
    link.port = port = _Port(b"abcdef")
    assert link.read() == b"abcdef"
    assert [size for size, _ in port.reads] == [1, 5]
    assert link.read() == b""  # nothing came within the timeout
    port.data += b"g"
    assert link.read() == b"g"  # one byte and nothing waiting: no second read
    assert [size for size, _ in port.reads] == [1, 5, 1, 1]


def test_a_url_port_is_read_whole_at_a_zero_timeout_and_its_timeout_restored():
    link = SerialLink("socket://localhost:1")
    link.port = port = _Port(b"x" * 3000, in_waiting=1)  # a URL handler's in_waiting: 0 or 1, not a count
    assert link.read() == b"x" * 3000
    assert port.reads == [(1, 0.05), (1 << 16, 0)]
    assert port.timeout == 0.05


def test_a_url_port_restores_its_timeout_when_the_read_fails():
    class Failing(_Port):
        def read(self, size: int = 1) -> bytes:
            if self.timeout == 0:
                raise serial.SerialException("device reports readiness to read but returned no data")
            return super().read(size)

    link = SerialLink("rfc2217://localhost:1")
    link.port = port = Failing(b"xy")
    with pytest.raises(serial.SerialException):
        link.read()
    assert port.timeout == 0.05


def test_a_real_loop_url_reads_a_frame_in_one_call():
    link = SerialLink("loop://")
    assert link.open(lambda: False)
    assert link.last_error is None
    assert link.port.timeout == 0.05 and link.port.baudrate == 3_000_000
    link.port.write(b"\x00" + bytes(range(1, 200)) * 5)
    assert len(link.read()) == 1 + 199 * 5
    link.close()
    assert link.port is None


def test_the_baudrate_given_is_the_ports():
    link = SerialLink("loop://", baudrate=115200)
    assert link.open(lambda: False)
    assert link.port.baudrate == 115200


def test_open_waits_for_the_port_warning_once_per_reason(monkeypatch, caplog):
    """With ``wait`` the link retries every ``retry_s`` until the port appears; a reason is warned once, a new
    one again; the port is opened at the link's baudrate and a 50 ms timeout."""
    failures = [OSError(errno.ENOENT, "x"), OSError(errno.ENOENT, "x"), OSError(errno.EACCES, "x")]
    opened: list[tuple[str, int, float]] = []

    def serial_for_url(url, baudrate, timeout):
        if failures:
            raise failures.pop(0)
        opened.append((url, baudrate, timeout))
        return _Port(b"")

    sleeps: list[float] = []
    monkeypatch.setattr(serial, "serial_for_url", serial_for_url)
    monkeypatch.setattr(serial_link.time, "sleep", sleeps.append)
    link = SerialLink("/dev/ttyX", baudrate=9600, retry_s=0.25)
    with caplog.at_level(logging.WARNING, logger="maghand.io.serial_link"):
        assert link.open(lambda: False)
    assert opened == [("/dev/ttyX", 9600, 0.05)]
    assert sleeps == [0.25, 0.25, 0.25]
    warnings = [r.getMessage() for r in caplog.records]
    assert warnings == [
        "cannot open /dev/ttyX: no such port (is the device plugged in? check the path); waiting for it",
        "cannot open /dev/ttyX: permission denied (add your user to the 'dialout' group, or fix the device's "
        "permissions); waiting for it",
    ]
    assert link.last_error is None  # opened: the last attempt did not fail


def test_open_without_wait_gives_up_at_once_and_says_why(monkeypatch, caplog):
    calls = []

    def serial_for_url(url, baudrate, timeout):
        calls.append(url)
        raise serial.SerialException("[Errno 16] Device or resource busy: '/dev/ttyX'")

    monkeypatch.setattr(serial, "serial_for_url", serial_for_url)
    monkeypatch.setattr(serial_link.time, "sleep", lambda s: pytest.fail("slept without wait"))
    link = SerialLink("/dev/ttyX", wait=False)
    with caplog.at_level(logging.WARNING, logger="maghand.io.serial_link"):
        assert not link.open(lambda: False)
    assert calls == ["/dev/ttyX"]
    assert link.port is None
    assert link.last_error == "the port is busy (another program has it open)"
    assert [r.getMessage() for r in caplog.records] == [f"cannot open /dev/ttyX: {link.last_error}"]


@pytest.mark.parametrize("error", [OSError(errno.ENOENT, "x"), ValueError("bad url")])
def test_open_stops_waiting_when_told(monkeypatch, error):
    tries = []

    def serial_for_url(url, baudrate, timeout):
        tries.append(url)
        raise error

    monkeypatch.setattr(serial, "serial_for_url", serial_for_url)
    monkeypatch.setattr(serial_link.time, "sleep", lambda s: None)
    link = SerialLink("/dev/ttyX")
    assert not link.open(lambda: len(tries) >= 3)
    assert len(tries) == 3
    assert link.port is None and link.last_error == describe_open_error(error)


def test_open_told_to_stop_first_does_not_try():
    link = SerialLink("loop://")
    assert not link.open(lambda: True)
    assert link.port is None


def test_other_errors_of_the_open_are_not_swallowed(monkeypatch):
    def serial_for_url(url, baudrate, timeout):
        raise TypeError("a bug, not a missing device")

    monkeypatch.setattr(serial, "serial_for_url", serial_for_url)
    with pytest.raises(TypeError, match="a bug"):
        SerialLink("/dev/ttyX").open(lambda: False)


@pytest.mark.parametrize("close_fails", [False, True])
def test_close_forgets_the_port_even_when_a_vanished_device_fails_to_close(close_fails):
    link = SerialLink("/dev/ttyX")
    link.port = port = _Port(b"", close_fails=close_fails)
    link.close()
    assert port.closed and link.port is None
    link.close()  # a second close: nothing to close


def test_the_defaults_are_a_fast_link_that_waits():
    link = SerialLink("/dev/ttyX")
    assert (link.url, link.baudrate, link.retry_s, link.wait) == ("/dev/ttyX", 3_000_000, 0.5, True)
    assert link.port is None and link.last_error is None
