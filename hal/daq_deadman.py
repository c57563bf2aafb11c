"""The DAQ backend's software dead-man: a process that drives the coil to its safe value
when the daemon stops writing (``docs/daq-wiring.md``, "The software dead-man").

:meth:`hal.daq.DaqRig.open` starts it (:func:`start`: ``python -m hal.daq_deadman``, its own
session, so a terminal's signals do not reach it) and shares one page with it, a
:class:`Beat` in a ``memfd``: the daemon stores its write count there on every write (a
store, no system call; with the time of the read before it) and reads the ``tripped``
flag before every write. The dead-man
opens the card through its own comedi handle and polls every ``deadman_s / 5``:

* the daemon died (SIGKILL, a crash, the OOM killer): it writes the safe output code once
  and exits; the kernel tells it at once (``PR_SET_PDEATHSIG``, SIGUSR1), the poll checks
  ``getppid()`` too;
* the write count stood still for more than ``deadman_s`` after the first write (SIGSTOP,
  a debugger, a hung loop): it writes the safe code, sets ``tripped`` (the daemon's next
  write is refused and faults), and writes the safe code again at every poll for as long
  as the daemon lives, so a write already under way when the daemon resumes is
  overwritten within one poll;
* the daemon closed the card (``closing``): it exits without writing.

Each trip is reported as one line on its standard error (the daemon's). SIGINT, SIGTERM
and SIGHUP are ignored: a service stop signals every process of the unit, and the daemon's
landing must not be cut short; the dead-man ends after the daemon.
"""

from __future__ import annotations

import argparse
import ctypes
import mmap
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

#: The command that runs a dead-man (its options follow).
COMMAND = [sys.executable, "-m", "hal.daq_deadman"]
#: Longest wait for a dead-man to open the card and report ready, s.
START_TIMEOUT_S = 10.0
#: Polls per ``deadman_s``.
POLLS_PER_DEADMAN = 5
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


class Beat(ctypes.Structure):
    """The page the daemon and its dead-man share."""

    _fields_ = [
        ("writes", ctypes.c_uint64),     # daemon: writes so far (the heartbeat)
        ("last_ns", ctypes.c_int64),     # daemon: CLOCK_MONOTONIC of its last write's read
        ("tripped", ctypes.c_uint32),    # dead-man: the output is held at the safe value
        ("closing", ctypes.c_uint32),    # daemon: the card is being closed, exit quietly
        ("ready", ctypes.c_uint32),      # dead-man: the card is open, watching
        ("trips", ctypes.c_uint32),      # dead-man: safe writes made
    ]


class DeadMan:
    """A running dead-man process and the shared :class:`Beat` (:func:`start`)."""

    def __init__(self, proc: subprocess.Popen[bytes], shm: mmap.mmap, beat: Beat) -> None:
        self.proc = proc
        self._shm = shm
        self.beat = beat

    def close(self) -> None:
        """Tell the dead-man the card is closed and wait for it to exit (kill it after
        1 s). Idempotent."""
        if self.proc.returncode is None:
            self.beat.closing = 1
            try:
                self.proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start(*, device: str, library: str | None, ao_subdevice: int, ao_channel: int,
          ao_range: int, safe_raw: int, safe_u_v: float, deadman_s: float) -> DeadMan:
    """Start a dead-man on ``device``'s output channel (safe code ``safe_raw``, the
    control voltage ``safe_u_v``) and wait until it watches.

    Raises
    ------
    RuntimeError
        The process did not start or could not open the card (its standard error says why).
    """
    fd = os.memfd_create("maglev-rt-daq-deadman")
    try:
        os.ftruncate(fd, mmap.PAGESIZE)
        shm = mmap.mmap(fd, mmap.PAGESIZE)
        beat = Beat.from_buffer(shm)
        args = [f"--beat-fd={fd}", f"--parent-pid={os.getpid()}", f"--device={device}",
                f"--ao-subdevice={ao_subdevice}", f"--ao-channel={ao_channel}",
                f"--ao-range={ao_range}", f"--safe-raw={safe_raw}",
                f"--safe-u-v={safe_u_v}", f"--deadman-s={deadman_s}"]
        if library:
            args.append(f"--library={library}")
        proc = subprocess.Popen([*COMMAND, *args], pass_fds=(fd,), start_new_session=True,
                                stdin=subprocess.DEVNULL)
    finally:
        os.close(fd)
    deadline = time.monotonic() + START_TIMEOUT_S
    while not beat.ready:
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.returncode is None:
                proc.kill()
            proc.wait()
            raise RuntimeError(f"the dead-man process did not start (exit {proc.returncode};"
                               " its reason is on standard error)")
        time.sleep(0.005)
    return DeadMan(proc, shm, beat)


def watch(c: Any, dev: Any, beat: Beat, *, parent_pid: int, ao: tuple[int, int, int],
          safe_raw: int, safe_u_v: float, deadman_s: float) -> None:
    """Poll ``beat`` until the daemon closes the card (return) or dies (the process exits);
    write the safe code as the module docstring says."""
    poll_s = deadman_s / POLLS_PER_DEADMAN
    deadman_ns = int(deadman_s * 1e9)
    last, last_ns = beat.writes, time.monotonic_ns()
    sub, chan, rng = ao
    where = f"subdevice {sub} channel {chan}"

    def since_write_ms(now: int) -> float:
        """Since the daemon's last write (its own time if it gave one, else when seen)."""
        return (now - (beat.last_ns or last_ns)) * 1e-6

    def safe(why: str) -> None:
        ok = c.data_write(dev, sub, chan, rng, 0, safe_raw) >= 0
        if not beat.trips or not ok:  # one unbuffered write: also from the signal handler
            os.write(2, (f"maglev-rt daq dead-man: {why}: output {where} " + (
                f"driven to the safe value {safe_u_v:g} V (code {safe_raw})" if ok
                else "NOT driven to the safe value: comedi_data_write failed") + "\n").encode())
        beat.trips += 1

    def died(signum: int = 0, frame: object = None) -> None:
        """The daemon's death (the kernel's PR_SET_PDEATHSIG, or seen by a poll)."""
        if os.getppid() != parent_pid:  # not a thread of the daemon that ended
            safe(f"the daemon (pid {parent_pid}) died; "
                 f"{since_write_ms(time.monotonic_ns()):.1f} ms since its last write")
            os._exit(0)

    # Warned at once of the daemon's death, before its service manager can kill the unit.
    signal.signal(signal.SIGUSR1, died)
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0)
    died()  # it may have died before the prctl

    while True:
        time.sleep(poll_s)
        now = time.monotonic_ns()
        if beat.closing:
            return
        writes = beat.writes
        if writes != last:
            last, last_ns = writes, now
        died()
        if beat.tripped or (writes and now - last_ns > deadman_ns):
            if not beat.tripped:
                beat.tripped = 1
            safe(f"no write from the daemon (pid {parent_pid}) for {since_write_ms(now):.1f} ms"
                 f" (> deadman_s = {deadman_s * 1e3:g} ms: stopped or hung); its writes are"
                 " refused from now on")


def main(argv: Sequence[str] | None = None) -> int:
    """The dead-man process (started by :func:`start`); 0 when done, 1 when the card could
    not be opened."""
    from hal import daq

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    p = argparse.ArgumentParser(prog="python -m hal.daq_deadman")
    for name in ("beat-fd", "parent-pid", "ao-subdevice", "ao-channel", "ao-range",
                 "safe-raw"):
        p.add_argument(f"--{name}", type=int, required=True)
    p.add_argument("--device", required=True)
    p.add_argument("--library", default=None)
    p.add_argument("--safe-u-v", type=float, required=True)
    p.add_argument("--deadman-s", type=float, required=True)
    a = p.parse_args(argv)
    shm = mmap.mmap(a.beat_fd, mmap.PAGESIZE)
    beat = Beat.from_buffer(shm)
    try:
        c = daq._bind_comedi(a.library)
    except Exception as e:
        print(f"maglev-rt daq dead-man: {e}", file=sys.stderr)
        return 1
    dev = c.open(a.device.encode())
    if not dev:
        print(f"maglev-rt daq dead-man: cannot open {a.device}", file=sys.stderr)
        return 1
    dev = ctypes.c_void_p(dev)
    beat.ready = 1
    try:
        watch(c, dev, beat, parent_pid=a.parent_pid,
              ao=(a.ao_subdevice, a.ao_channel, a.ao_range), safe_raw=a.safe_raw,
              safe_u_v=a.safe_u_v, deadman_s=a.deadman_s)
    finally:
        c.close(dev)  # the shared page goes with the process
    return 0


if __name__ == "__main__":
    sys.exit(main())
