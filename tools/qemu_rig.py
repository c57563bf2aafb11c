"""The rig's ARM firmware under QEMU, on a pty: ``python -m tools.qemu_rig`` (README, "HIL
with the ARM firmware under QEMU").

QEMU (``-M netduinoplus2``, ``make -C firmware qemu``'s ELF) gets USART1 (the host link) and
USART2 (the firmware's text lines) on unix-socket chardevs; a thread bridges USART1 to a new
pty and drops what nobody reads (counted), where QEMU's own ``-serial pty`` polls for the
host for up to a second and blocks the emulated CPU while nobody reads. As with the host
build, stdout's first line is the URL for ``maglev-rt run --device``; stderr carries the
firmware's lines and, at exit (SIGTERM, SIGINT, ``--duration-s``, QEMU ending), its counters
and latency, and the bridge's. QEMU dies with this process.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import math
import os
import random
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KERNEL = ROOT / "firmware" / "build" / "qemu.elf"
PR_SET_PDEATHSIG = 1


class Bridge(threading.Thread):
    """USART1 <-> the pty master, USART2 -> stderr, in one thread that never blocks on the
    pty: rig bytes the pty cannot take are dropped and counted."""

    def __init__(self, link: socket.socket, text: socket.socket, master: int,
                 corrupt_rate: float, seed: int, priority: int) -> None:
        super().__init__(name="qemu-bridge", daemon=True)
        self.link, self.text, self.master = link, text, master
        self.corrupt_rate, self.rng, self.priority = corrupt_rate, random.Random(seed), priority
        self.up, self.summary, self.gone = threading.Event(), threading.Event(), threading.Event()
        self.to_host = self.to_rig = self.dropped = self.corrupted = 0
        self._frame = bytearray()
        self._line = b""

    def run(self) -> None:
        _fifo(self.priority)  # this thread only: it carries every frame
        sel = selectors.DefaultSelector()
        sel.register(self.link, selectors.EVENT_READ, self._from_rig)
        sel.register(self.text, selectors.EVENT_READ, self._from_text)
        sel.register(self.master, selectors.EVENT_READ, self._from_host)
        while not self.gone.is_set():
            for key, _ in sel.select(0.5):
                key.data()

    def _from_rig(self) -> None:
        data = self.link.recv(4096)
        if not data:
            self.gone.set()
            return
        if self.corrupt_rate > 0.0:
            data = self._corrupt(data)
        try:
            n = os.write(self.master, data)
        except BlockingIOError:  # nobody reads the pty: drop, never stall the rig
            n = 0
        self.to_host += n
        self.dropped += len(data) - n

    def _corrupt(self, data: bytes) -> bytes:
        """Whole frames (up to their 0x00 delimiter), one byte XOR-ed at corrupt_rate."""
        out = bytearray()
        for b in data:
            self._frame.append(b)
            if b == 0:
                if len(self._frame) > 1 and self.rng.random() < self.corrupt_rate:
                    self._frame[self.rng.randrange(len(self._frame) - 1)] ^= \
                        self.rng.randrange(1, 256)
                    self.corrupted += 1
                out += self._frame
                self._frame.clear()
        return bytes(out)

    def _from_host(self) -> None:
        try:
            data = os.read(self.master, 4096)
        except OSError:
            return
        self.link.sendall(data)
        self.to_rig += len(data)

    def _from_text(self) -> None:
        data = self.text.recv(4096)
        if not data:
            self.gone.set()
            return
        *lines, self._line = (self._line + data).split(b"\n")
        for raw in lines:
            line = raw.decode("ascii", "replace")
            print(line, file=sys.stderr, flush=True)
            if line == "fw-qemu: up":
                self.up.set()
            elif line.startswith("fw-qemu: tick_late_us"):  # the summary's last line
                self.summary.set()


def _fifo(priority: int) -> None:
    """This thread under SCHED_FIFO ``priority`` where permitted (0: left as it is)."""
    if priority > 0:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _child_setup(priority: int) -> None:
    """In QEMU's process before exec: die with the launcher; SCHED_FIFO where permitted."""
    ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    _fifo(priority)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m tools.qemu_rig", description=__doc__.split(
        "\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kernel", type=Path, default=KERNEL,
                   help="the firmware ELF (make -C firmware qemu; default: %(default)s)")
    p.add_argument("--qemu", default="qemu-system-arm", help="the emulator binary")
    p.add_argument("--priority", type=int, default=70,
                   help="SCHED_FIFO priority of QEMU and the bridge where permitted; 0: normal")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    p.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="fraction of the rig's frames with one byte XOR-ed")
    p.add_argument("--seed", type=int, default=0, help="of the corruption")
    args = p.parse_args(argv)
    if not 0 <= args.priority <= 99 or not 0.0 <= args.corrupt_rate <= 1.0:
        p.error("--priority is 0..99 and --corrupt-rate 0..1")
    if not args.kernel.is_file():
        p.error(f"no firmware at {args.kernel}: run `make -C firmware qemu`")
    if shutil.which(args.qemu) is None:
        p.error(f"{args.qemu} not found: apt-get install qemu-system-arm")
    return args


def _policy(pid: int) -> str:
    try:
        fifo = os.sched_getscheduler(pid) == os.SCHED_FIFO
        return f"SCHED_FIFO {os.sched_getparam(pid).sched_priority}" if fifo else \
            "the normal scheduler (SCHED_FIFO not permitted or not asked for)"
    except OSError:
        return "unknown scheduling"


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with tempfile.TemporaryDirectory(prefix="qemu-rig-") as tmp:
        listeners = [socket.create_server(f"{tmp}/{n}", family=socket.AF_UNIX, backlog=1)
                     for n in ("link", "text")]
        for s in listeners:
            s.settimeout(20.0)
        qemu_err = open(f"{tmp}/stderr", "w+b")  # noqa: SIM115 (shown if QEMU fails)
        qemu = subprocess.Popen(
            [args.qemu, "-M", "netduinoplus2", "-nographic", "-monitor", "none",
             "-kernel", str(args.kernel),
             "-chardev", f"socket,id=link,path={tmp}/link",
             "-chardev", f"socket,id=text,path={tmp}/text",
             "-serial", "chardev:link", "-serial", "chardev:text"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=qemu_err,
            preexec_fn=lambda: _child_setup(args.priority))

        def said() -> str:  # QEMU's stderr
            qemu_err.seek(0)
            return qemu_err.read().decode(errors="replace").strip()

        try:
            link, text = (s.accept()[0] for s in listeners)
        except OSError:
            qemu.kill()
            print(f"qemu-rig: {args.qemu} did not connect (exit {qemu.wait()}): {said()}",
                  file=sys.stderr)
            return 1
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF mapping, before anyone writes
        os.set_blocking(master, False)
        bridge = Bridge(link, text, master, args.corrupt_rate, args.seed, args.priority)
        bridge.start()
        if not bridge.up.wait(20.0):
            qemu.kill()
            print("qemu-rig: the firmware never said it was up", file=sys.stderr)
            return 1
        print(f"serial://{os.ttyname(slave)}", flush=True)
        print(f"qemu-rig: {args.qemu} pid {qemu.pid} under {_policy(qemu.pid)}",
              file=sys.stderr, flush=True)
        t_end = time.monotonic() + (math.inf if args.duration_s is None else args.duration_s)
        while not stop.is_set() and not bridge.gone.is_set() and qemu.poll() is None \
                and time.monotonic() < t_end:
            stop.wait(min(0.1, max(0.0, t_end - time.monotonic())))
        died = qemu.poll() is not None or bridge.gone.is_set()
        if not died:
            text.sendall(b"S")  # the firmware answers with its counters and latency
            bridge.summary.wait(3.0)
        qemu.terminate()
        try:
            qemu.wait(5.0)
        except subprocess.TimeoutExpired:
            qemu.kill()
            qemu.wait()
        print(f"qemu-rig: bridge: {bridge.to_host} bytes to the host ({bridge.dropped} "
              f"dropped: nobody read the pty; {bridge.corrupted} frames corrupted), "
              f"{bridge.to_rig} bytes to the rig", file=sys.stderr, flush=True)
        if died:
            print(f"qemu-rig: {args.qemu} ended on its own (exit {qemu.returncode}) {said()}",
                  file=sys.stderr, flush=True)
        qemu_err.close()
        bridge.gone.set()
        bridge.join(1.0)
        os.close(slave)
        os.close(master)
        return 1 if died else 0


if __name__ == "__main__":
    sys.exit(main())
