"""hal.serial.SerialRig over loop:// (framing) and over a real pty with a fake firmware."""

from __future__ import annotations

import contextlib
import json
import os
import select
import shutil
import tempfile
import termios
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import protocol as proto
from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    STATUS_STALE,
    HalError,
    HalOpenError,
    HalReadError,
    HalWriteError,
    Sample,
)
from hal.serial import SerialRig
from tests.conftest import default_device

ROOT = Path(__file__).resolve().parents[1]

# ----------------------------------------------------------------------------- loop://


@pytest.fixture
def loop_rig() -> Iterator[SerialRig]:
    rig = default_device("serial", "loop://")
    rig.open()
    yield rig
    rig.close()


def test_loop_echo_of_own_command_is_not_a_sample(loop_rig: SerialRig) -> None:
    loop_rig.write(1.25)
    s = Sample()
    loop_rig.read(s)
    assert s.status == STATUS_STALE
    c = loop_rig.counters()
    assert c["unexpected_messages"] == 1 and c["frames_ok"] == 1 and c["commands_sent"] == 1


def test_loop_newest_sample_wins_and_corruption_never_reaches_out(loop_rig: SerialRig) -> None:
    port = loop_rig.serial_port
    bad = bytearray(proto.encode_sample(3, 0, 9.0, 0.0, 0))
    bad[-3] ^= 0x40  # the CRC's low byte (not a COBS code byte)
    port.write(proto.encode_sample(1, 0, 0.1, 1.0, 0) + proto.encode_sample(2, 0, 0.2, 1.0, 0)
               + bytes(bad))
    s = Sample()
    loop_rig.read(s)
    assert (s.status, s.seq, s.y_v) == (STATUS_OK, 2, pytest.approx(0.2))
    assert loop_rig.counters()["rejected_bad_crc"] == 1
    loop_rig.read(s)
    assert s.status == STATUS_STALE and s.seq == 2 and s.y_v == pytest.approx(0.2)


def test_loop_frame_split_across_reads(loop_rig: SerialRig) -> None:
    f = proto.encode_sample(10, 0, -0.5, 2.0, proto.FLAG_ARMED)
    s = Sample()
    loop_rig.serial_port.write(f[:7])
    loop_rig.read(s)
    assert s.status == STATUS_STALE
    loop_rig.serial_port.write(f[7:])
    loop_rig.read(s)
    assert (s.status, s.seq, s.y_v) == (STATUS_OK, 10, pytest.approx(-0.5))
    assert loop_rig.u_applied_v == pytest.approx(2.0)
    assert loop_rig.rig_flags == proto.FLAG_ARMED and not loop_rig.watchdog_tripped


def test_loop_sensor_fault_is_invalid_and_gaps_counted(loop_rig: SerialRig) -> None:
    port = loop_rig.serial_port
    s = Sample()
    port.write(proto.encode_sample(1, 0, 0.0, 0.0, 0))
    loop_rig.read(s)
    port.write(proto.encode_sample(5, 0, 0.0, 0.0, proto.FLAG_SENSOR_FAULT))
    loop_rig.read(s)
    assert s.status == STATUS_INVALID and s.seq == 5
    assert loop_rig.counters()["seq_lost"] == 3
    port.write(proto.encode_sample(5, 0, 0.0, 0.0, 0))  # a repeat is not a new sample
    loop_rig.read(s)
    assert s.status == STATUS_STALE and loop_rig.counters()["seq_duplicates"] == 1


def test_loop_status_frame_kept(loop_rig: SerialRig) -> None:
    st = proto.StatusMsg(1, 2, 1, 0, proto.FLAG_WATCHDOG, 100, 1, 5, 0, 5)
    loop_rig.serial_port.write(proto.encode_status(st))
    loop_rig.read(Sample())
    assert loop_rig.last_status == st


def test_loop_the_rigs_pairing_report_shows_in_counters(loop_rig: SerialRig) -> None:
    """STATUS's pairing fields reach counters() (-1 before the first STATUS)."""
    s = Sample()
    assert loop_rig.counters()["rig_s2c_us"] == -1
    loop_rig.serial_port.write(proto.encode_status(proto.StatusMsg(
        1, 2, 2, 0, 0, 50, 0, 3, 0, 3, 170, 210, 1, 2, 3)))
    loop_rig.read(s)
    c = loop_rig.counters()
    assert (c["rig_s2c_us"], c["rig_sample_age_us"], c["rig_answers_duplicate"],
            c["rig_answers_stale"], c["rig_answers_reordered"]) == (170, 210, 1, 2, 3)


def test_loop_every_command_names_the_sample_it_was_computed_from() -> None:
    """Every COMMAND on the wire (loop:// echoes it back) names the sample the newest
    read() published: 0 before any, the same one again after a stale read (counted as
    answers_repeated)."""
    rig = default_device("serial", "loop://")
    rig.open()
    try:
        seen: list[int] = []
        take = rig._take

        def spy(m: proto.Message) -> None:
            if isinstance(m, proto.CommandMsg):
                seen.append(m.sample_seq)
            take(m)

        rig._take = spy  # type: ignore[method-assign]
        s = Sample()
        rig.write(0.0)
        for seq in (7, 8):
            rig.serial_port.write(proto.encode_sample(seq, 0, 0.0, 0.0, 0))
            rig.read(s)
            rig.write(0.0)
        rig.read(s)
        rig.write(0.0)  # after a stale read: 8 again
        rig.read(s)
        assert seen == [0, 7, 8, 8]
        assert rig.counters()["answers_repeated"] == 1
    finally:
        rig.close()


def test_loop_a_rig_of_another_protocol_version_is_refused_by_name(loop_rig: SerialRig) -> None:
    """A version 1 SAMPLE (CRC-valid): read() raises naming both versions."""
    body = proto.SAMPLE_BODY.pack(1, 0, 0, 0, 0)
    payload = bytes([1, proto.TYPE_SAMPLE]) + body
    loop_rig.serial_port.write(
        proto.cobs_encode(payload + proto.crc16(payload).to_bytes(2, "little")) + b"\0")
    with pytest.raises(HalReadError, match="protocol version 1, this host version 2"):
        loop_rig.read(Sample())


def test_loop_read_timeout_waits_then_reports_stale() -> None:
    rig = default_device("serial", "loop://", read_timeout_s=0.02)
    rig.open()
    try:
        s = Sample()
        t0 = time.monotonic()
        rig.read(s)
        assert s.status == STATUS_STALE
        assert time.monotonic() - t0 < 1.0
    finally:
        rig.close()


def test_write_refuses_values_outside_wire_range(loop_rig: SerialRig) -> None:
    for bad in (float("nan"), 11.0, -float("inf")):
        with pytest.raises(HalWriteError, match="loop://"):
            loop_rig.write(bad)


def test_use_before_open_and_double_close() -> None:
    rig = default_device("serial", "loop://")
    with pytest.raises(HalReadError):
        rig.read(Sample())
    with pytest.raises(HalWriteError):
        rig.write(0.0)
    rig.close()
    rig.open()
    rig.close()
    rig.close()
    with pytest.raises(HalError):
        rig.read(Sample())


def test_open_error_names_the_port() -> None:
    with pytest.raises(HalOpenError, match="/dev/no-such-tty-xyz"):
        default_device("serial", "/dev/no-such-tty-xyz").open()
    with pytest.raises(HalOpenError, match="bogus"):
        default_device("serial", "bogus://x").open()


# ----------------------------------------------------------------------------- pty


class FakeFirmware:
    """Minimal rig on the master side of a pty: answers each COMMAND with a SAMPLE."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self.commands: list[proto.CommandMsg] = []
        self.raw_rx = bytearray()
        self._stop = threading.Event()
        self._seq = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def _run(self) -> None:
        dec = proto.StreamDecoder()
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.01)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            self.raw_rx += data
            for m in dec.feed(data):
                if isinstance(m, proto.CommandMsg):
                    self.commands.append(m)
                    self._seq += 1
                    self.send(proto.encode_sample(self._seq, 0, 0.01 * self._seq, m.u_v, 1))

    def hang_up(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        os.close(self.master)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.fixture
def fw() -> Iterator[FakeFirmware]:
    f = FakeFirmware()
    yield f
    f.close()


def read_ok(rig: SerialRig, s: Sample, timeout_s: float = 2.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        rig.read(s)
        if s.status == STATUS_OK:
            return
    raise AssertionError("no sample")


def test_pty_is_raw_after_open(fw: FakeFirmware) -> None:
    rig = default_device("serial", fw.path)
    rig.open()
    try:
        attrs = termios.tcgetattr(rig.serial_port.fileno())
        lflag, oflag, iflag = attrs[3], attrs[1], attrs[0]
        assert not lflag & (termios.ICANON | termios.ECHO | termios.ISIG)
        assert not oflag & termios.OPOST
        assert not iflag & (termios.ICRNL | termios.INLCR | termios.IXON)
        # Bytes that a cooked tty would mangle (CR, ^C, ^S, ^D) pass through unchanged.
        payload = proto.encode_command(0x0D030413, 0.0, 0)
        # through the rig's own write path: pyserial's write with the rig's 2 ms timeout
        # raises after a complete write merely preempted past it (failed under two busy
        # processes; see SerialRig._write_fd)
        rig._write_fd(rig.serial_port.fileno(), payload)
        end = time.monotonic() + 2.0
        while bytes(fw.raw_rx) != payload and time.monotonic() < end:
            time.sleep(0.005)
        assert bytes(fw.raw_rx) == payload
    finally:
        rig.close()


def test_pty_round_trip_flags_and_disarm_on_close(fw: FakeFirmware) -> None:
    rig = default_device("serial", fw.path, read_timeout_s=0.05)
    rig.open()
    s = Sample()
    rig.write(1.5)
    read_ok(rig, s)
    assert rig.u_applied_v == pytest.approx(1.5) and s.seq == 1
    rig.write(2.0)
    read_ok(rig, s)
    assert rig.u_applied_v == pytest.approx(2.0) and s.seq == 2
    rig.rearm()
    rig.write(0.5)
    read_ok(rig, s)
    rig.close()
    end = time.monotonic() + 2.0
    while len(fw.commands) < 4 and time.monotonic() < end:
        time.sleep(0.005)
    flags = [c.flags for c in fw.commands]
    arm, clear = proto.FLAG_CMD_ARM, proto.FLAG_CMD_CLEAR_WATCHDOG
    assert flags == [arm | clear, arm, arm | clear, 0]
    assert fw.commands[-1].u_v == proto.SAFE_U_V
    assert [c.seq for c in fw.commands] == [1, 2, 3, 4]


def test_pty_open_discards_stale_input(fw: FakeFirmware) -> None:
    fw.send(proto.encode_sample(99, 0, 1.0, 1.0, 0))
    time.sleep(0.02)
    rig = default_device("serial", fw.path)
    rig.open()
    try:
        s = Sample()
        rig.read(s)
        assert s.status == STATUS_STALE
    finally:
        rig.close()


def test_pty_peer_hang_up_raises_read_error(fw: FakeFirmware) -> None:
    rig = default_device("serial", fw.path)
    rig.open()
    try:
        fw.hang_up()
        with pytest.raises(HalReadError, match=fw.path):
            for _ in range(100):
                rig.read(Sample())
                time.sleep(0.001)
    finally:
        rig.close()


def test_pty_garbage_is_counted_not_delivered(fw: FakeFirmware) -> None:
    rig = default_device("serial", fw.path)
    rig.open()
    try:
        s = Sample()
        fw.send(b"\x00" + bytes(range(1, 200)) + b"\x00\x07\x07\x00")
        fw.send(proto.encode_sample(7, 0, 0.25, 0.0, 0))
        read_ok(rig, s)
        assert (s.seq, s.y_v) == (7, pytest.approx(0.25))
        c = rig.counters()
        assert c["rejected_bad_length"] + c["rejected_bad_cobs"] == 2
    finally:
        rig.close()


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=300), seed=st.integers(0, 2**31))
def test_loop_random_and_mutated_bytes_never_raise_out_of_the_backend(
    data: bytes, seed: int
) -> None:
    import random

    rng = random.Random(seed)
    sent = [proto.encode_sample(i + 1, 0, rng.randint(-20000, 20000) * proto.VOLT_LSB_V, 0.0, 0)
            for i in range(3)]
    stream = bytearray(data + b"".join(sent))
    if stream and rng.random() < 0.5:
        stream[rng.randrange(len(stream))] ^= rng.randrange(1, 256)
    rig = default_device("serial", "loop://")
    rig.open()
    try:
        rig.serial_port.write(bytes(stream))
        s = Sample()
        rig.read(s)  # never raises on any input
        assert s.status in (STATUS_OK, STATUS_STALE, STATUS_INVALID)
        if s.status != STATUS_STALE:
            assert -10.0 <= s.y_v <= 10.0
            assert s.seq in (1, 2, 3), "only frames that were sent, never a corrupted one"
    finally:
        rig.close()


# ----------------------------------------------------------------------------- USB serial
# A fake sysfs tree (SerialRig's sysfs_root) behind a real pty: /dev/pts/N is tty "N".

NOBODY = 65534


def fake_sysfs(root: Path, tty_name: str, driver: str, latency_ms: int | None) -> Path:
    """``root/class/tty/<name>/device`` -> a usb-serial port with ``driver`` (and a
    ``latency_timer`` file holding ``latency_ms``, root-owned 0644 as in sysfs)."""
    port = root / "bus" / "usb-serial" / "devices" / tty_name
    port.mkdir(parents=True)
    drv = root / "bus" / "usb-serial" / "drivers" / driver
    drv.mkdir(parents=True)
    (port / "driver").symlink_to(drv)
    if latency_ms is not None:
        (port / "latency_timer").write_text(f"{latency_ms}\n")
        (port / "latency_timer").chmod(0o644)
    (root / "class" / "tty" / tty_name).mkdir(parents=True)
    (root / "class" / "tty" / tty_name / "device").symlink_to(port)
    return port


def open_as_user(path: str, root: Path, policy: str) -> tuple[str, str, dict[str, int]]:
    """Open a SerialRig on ``path`` with the fake sysfs ``root`` as a user who may not write
    the latency timer (as root: in a child that became ``nobody``); (error, problem,
    counters)."""
    def attempt() -> tuple[str, str, dict[str, int]]:
        rig = SerialRig(path, 1_000_000, read_timeout_s=0.0, write_timeout_s=0.01,
                        low_latency=policy, sysfs_root=str(root))
        try:
            rig.open()
        except HalOpenError as e:
            return str(e), "", {}
        try:
            info = rig.port_info
            return "", info.problem if info else "", rig.counters()
        finally:
            rig.close()

    if os.geteuid() != 0:
        return attempt()
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: nobody, who may read but not write the 0644 file
        try:
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            os.write(w, json.dumps(attempt()).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r) as f:
        out = f.read()
    os.waitpid(pid, 0)
    err, problem, counters = json.loads(out)
    return err, problem, counters


@pytest.fixture
def pty_path() -> Iterator[str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    if os.geteuid() == 0:
        os.chown(path, NOBODY, -1)  # the child that became nobody opens it
    yield path
    os.close(slave)
    os.close(master)


@pytest.fixture
def sysfs_root() -> Iterator[Path]:
    root = Path(tempfile.mkdtemp(prefix="fake-sysfs-"))
    root.chmod(0o755)  # nobody traverses it (pytest's tmp_path is 0700)
    yield root
    shutil.rmtree(root)


@pytest.mark.parametrize("policy", ["require", "warn"])
def test_a_16_ms_latency_timer_that_cannot_be_set_is_refused_or_warned_naming_the_fix(
        pty_path: str, sysfs_root: Path, policy: str) -> None:
    name = os.path.basename(pty_path)
    port = fake_sysfs(sysfs_root, name, "ftdi_sio", 16)
    err, problem, counters = open_as_user(pty_path, sysfs_root, policy)
    message = err if policy == "require" else problem
    assert "16 ms latency" in message and "ftdi_sio" in message, message
    assert f"echo 1 | sudo tee /sys/bus/usb-serial/devices/{name}/latency_timer" in message
    assert "docs/99-maglev-rt-serial.rules" in message
    assert (port / "latency_timer").read_text() == "16\n"  # left as it was
    if policy == "require":
        assert 'low_latency = "warn"' in err
    else:  # opened, and the summary's device counters say what was found
        assert err == "" and counters["latency_timer_ms"] == 16, counters
    assert (ROOT / "docs" / "99-maglev-rt-serial.rules").read_text().count(
        'ATTR{latency_timer}="1"') == 1


def test_a_writable_latency_timer_is_set_to_1_ms(pty_path: str, sysfs_root: Path) -> None:
    port = fake_sysfs(sysfs_root, os.path.basename(pty_path), "ftdi_sio", 16)
    if os.geteuid() == 0:
        os.chown(port / "latency_timer", NOBODY, -1)  # the user may write it
    err, problem, counters = open_as_user(pty_path, sysfs_root, "require")
    assert (err, problem) == ("", "")
    assert (port / "latency_timer").read_text().strip() == "1"
    assert counters["latency_timer_ms"] == 1
    assert counters["async_low_latency"] == -1  # a pty answers TIOCGSERIAL with ENOTTY


def test_cdc_acm_has_no_latency_timer_and_says_usb_frames(pty_path: str,
                                                          sysfs_root: Path) -> None:
    fake_sysfs(sysfs_root, os.path.basename(pty_path), "cdc_acm", None)
    rig = SerialRig(pty_path, 1_000_000, read_timeout_s=0.0, write_timeout_s=0.01,
                    sysfs_root=str(sysfs_root))
    rig.open()
    try:
        info = rig.port_info
        assert info is not None and info.driver == "cdc_acm" and info.problem == ""
        assert "no latency timer" in info.text and "1 ms USB full-speed frames" in info.text
        assert rig.counters()["latency_timer_ms"] == -1
    finally:
        rig.close()


def test_a_pty_is_not_a_uart_and_opens_under_require(pty_path: str) -> None:
    rig = SerialRig(pty_path, 1_000_000, read_timeout_s=0.0, write_timeout_s=0.01)
    rig.open()  # the real /sys: a pty has no sysfs tty and no TIOCGSERIAL
    try:
        info = rig.port_info
        assert info is not None and info.low_latency is None and info.driver is None
        assert "not a UART" in info.text
    finally:
        rig.close()


def test_low_latency_policy_is_checked() -> None:
    with pytest.raises(ValueError, match="low_latency='sometimes'"):
        SerialRig("loop://", 1, read_timeout_s=0.0, write_timeout_s=0.0, low_latency="sometimes")
