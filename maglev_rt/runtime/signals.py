"""SIGINT, SIGTERM and SIGHUP as normal stop requests of ``maglev-rt run``.

A closed terminal or SSH session (SIGHUP) is a stop like Ctrl-C (SIGINT) or ``kill``
(SIGTERM): land, then ramp; a second one while landing ramps at once (the supervisor's
rule). The handler only stores strings, so it is safe at any moment of the start-up.
"""

from __future__ import annotations

import signal
from types import FrameType
from typing import Any

#: Signals that stop ``run`` normally (land, then ramp): Ctrl-C, kill, a closed terminal.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP as stop requests, from the first moment of ``run`` (a
    signal during the interpreter's own start, before any file or device is touched, still
    ends the process the default way).

    Before the loop exists a signal is remembered (:attr:`reason`); :meth:`attach` hands it
    to the loop, and from then on every signal sets the loop's ``stop_request`` (a second
    one while landing skips to the ramp: the supervisor's rule). The handler only sets
    strings: no exception is raised into whatever the main thread is doing (a device being
    opened finishes opening, then the loop ramps it to the safe value).
    """

    def __init__(self) -> None:
        self.reason = ""
        self.loop: Any = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        for sig in STOP_SIGNALS:
            self._old[sig] = signal.signal(sig, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.request(f"signal {signal.Signals(signum).name}")

    def request(self, why: str) -> None:
        """A stop request (a signal, or ``ctl stop`` from the socket thread)."""
        if not self.reason:
            self.reason = why
        if self.loop is not None:
            self.loop.stop_request = why

    def attach(self, loop: Any) -> None:
        """From now on signals go to ``loop`` (a signal that came earlier too)."""
        self.loop = loop
        if self.reason:
            loop.stop_request = self.reason
