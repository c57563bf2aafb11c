"""SIGINT, SIGTERM and SIGHUP as normal stop requests of ``maglev-rt run`` (README,
"Signals")."""

from __future__ import annotations

import signal
from types import FrameType
from typing import Any


class StopSignals:
    """Ctrl-C, kill and a closed terminal as stop requests, from the first moment of ``run``.

    Before the loop exists a signal is remembered (:attr:`reason`); :meth:`attach` hands it
    to the loop, and from then on every signal sets the loop's ``stop_request``. The handler
    only sets strings: no exception is raised into whatever the main thread is doing.
    """

    def __init__(self) -> None:
        self.reason = ""
        self.loop: Any = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopSignals:
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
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
