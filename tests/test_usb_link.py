"""USB serial adapters as the daemon meets them: the link models of the emulator and the C
host build (``--link``; :class:`hal.emulator.links.LinkModel`), in virtual time, then the
daemon over a real pty against ``python -m hal.emulator`` and the C host build.

What an FTDI cable does to the rig's stream (FTDI AN232B-04; Linux ftdi_sio): the chip
sends a USB packet when 62 bytes fill it or its latency timer (16 ms by default) runs out,
and the host's 512-byte read URB completes only on the timer's short packet or 8 full
packets. At 3.8 kB/s (a SAMPLE every 5 ms, a STATUS every 100 ms) four frames fill a packet
in 15 ms, restarting the timer, so the loop gets its samples in bursts 16 to 62 ms apart: more than three periods without a fresh sample, so the
daemon's stale-data check (``safety.stale_timeout_s``, 20 ms) ends the run at once, in the
first 25 ms, with the sphere still where it was. The sample-age check cannot be the one:
the newest sample of a burst is a young one (the older ones it supersedes are never used).
With the timer at 1 ms, or a USB CDC board's 1 ms frames, the loop flies as over a pty.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest

from hal.base import STATUS_OK, Sample
from hal.emulator.links import FTDI_PACKET, URB_PACKETS, LinkModel
from hal.protocol import encode_sample
from tests.conftest import default_device
from tests.test_firmware import make
from tests.test_hil import run_daemon, serial_config, start_serial_rig, stop

MS = 1_000_000
EMULATOR = [sys.executable, "-m", "hal.emulator"]
FRAME = encode_sample(1, 0, 0.0, 0.0, 0)  # 19 bytes on the wire


def deliveries(kind: str, writes: list[tuple[int, bytes]], until_ns: int,
               step_ns: int = 10_000) -> list[tuple[int, int]]:
    """(time, bytes) of every release of a :class:`LinkModel` fed ``writes`` (ns, frame),
    polled every ``step_ns``."""
    m = LinkModel(kind, 1_000_000, 0)
    out, pending = [], list(writes)
    for t in range(0, until_ns, step_ns):
        while pending and pending[0][0] <= t:
            m.put(pending.pop(0)[1], t)
        data, _ = m.take(t)
        if data:
            out.append((t, len(data)))
    return out


def test_ftdi16_releases_a_sample_stream_in_bursts_16_to_61_ms_apart() -> None:
    got = deliveries("ftdi16", [(k * 5 * MS, FRAME) for k in range(40)], 260 * MS)
    times = [t for t, _ in got]
    gaps = [b - a for a, b in itertools.pairwise([0, *times])]
    # four frames fill a packet in 15.05 ms, restarting the timer before it runs out: the
    # URB waits for a short packet, which comes when the phase slips (13 samples at once
    # after 61 ms, then three at 16 ms intervals, over again)
    assert min(gaps) >= 16 * MS and max(gaps) >= 60 * MS, gaps
    assert got[0][0] > 45 * MS  # the first burst: samples up to 45 ms old
    assert sum(n for _, n in got) == 40 * len(FRAME)  # nothing lost, in the end


def test_ftdi16_full_packets_wait_for_the_urb_or_the_timer() -> None:
    burst = bytes(FTDI_PACKET * URB_PACKETS)  # 8 full packets at once (4.96 ms at 1 Mbaud)
    got = deliveries("ftdi16", [(0, burst)], 40 * MS)
    assert got[0][1] == len(burst) and 4.9 * MS <= got[0][0] <= 5.0 * MS  # URB full
    got = deliveries("ftdi16", [(0, bytes(FTDI_PACKET * 2))], 40 * MS)
    assert got == [(got[0][0], FTDI_PACKET * 2)] and got[0][0] >= 16 * MS  # the timer's


def test_usb_fs_releases_on_the_next_frame_and_uart_at_the_line_rate() -> None:
    assert deliveries("usb-fs", [(300_000, FRAME)], 3 * MS) == [(MS, len(FRAME))]
    got = deliveries("uart", [(0, FRAME)], 1 * MS)
    assert sum(n for _, n in got) == len(FRAME) and got[-1][0] >= 190_000  # 10 us a byte
    assert deliveries("ftdi1", [(0, FRAME)], 3 * MS)[0] == (MS, len(FRAME))


def fly(tmp: Path, rig: list[str], link: str) -> tuple[int, dict, str]:
    """The daemon for 3 s against ``rig`` (levitating from the start) over ``link``."""
    p, port = start_serial_rig([*rig, "--link", link, "--initial-y-v", "0"],
                               "the rig printed no device path")
    tmp.mkdir(exist_ok=True)
    try:
        code, d, out = run_daemon(serial_config(tmp, port), tmp, 3.0)
    finally:
        err = stop(p)
    return code, d, out + err


def assert_caught_before_the_sphere_is_lost(code: int, d: dict, out: str) -> None:
    assert code == 4, out
    fault = d["faults"][0]
    assert fault.startswith("stale data: no fresh sample for "), fault
    assert not any("envelope" in e for e in d["events"]), d["events"]
    def at(what: str) -> float:
        return float(next(e for e in d["events"] if what in e).split("s ", 1)[0])

    # within the first bursts of the run (one gap over 20 ms), not after a fall
    assert at("fault:") - at("first valid sample") < 0.1, d["events"]
    assert d["final_state"] == "safe"


def assert_clean_flight(code: int, d: dict, out: str) -> None:
    assert code == 0 and d["faults"] == [], out
    assert d["final_state"] == "safe" and d["device"]["frames_ok"] > 400


def test_a_16_ms_ftdi_latency_timer_is_caught_before_the_sphere_is_lost(tmp_path: Path) -> None:
    assert_caught_before_the_sphere_is_lost(*fly(tmp_path, EMULATOR, "ftdi16"))


@pytest.mark.parametrize("link", ["ftdi1", "usb-fs"])
def test_a_1_ms_timer_or_usb_frames_fly_clean(tmp_path: Path, link: str) -> None:
    assert_clean_flight(*fly(tmp_path, EMULATOR, link))


@pytest.mark.requires("cc", "make")
def test_the_c_host_build_models_the_same_links(tmp_path: Path) -> None:
    r = make("host", tmp_path / "fw")
    assert r.returncode == 0, r.stdout + r.stderr
    exe = [str(tmp_path / "fw" / "host" / "maglev-fw-host")]
    # it boots as the document says: the sphere on its support, the coil at -3 V
    p, port = start_serial_rig(exe, "the firmware printed no device path")
    try:
        rig = default_device("serial", port, read_timeout_s=0.05)
        rig.open()
        s = Sample()
        rig.read(s)
        assert (s.status, s.y_v, rig.u_applied_v) == (STATUS_OK, 2.5, -3.0)
        rig.close()
    finally:
        stop(p)
    assert_caught_before_the_sphere_is_lost(*fly(tmp_path / "a", exe, "ftdi16"))
    assert_clean_flight(*fly(tmp_path / "b", exe, "ftdi1"))
