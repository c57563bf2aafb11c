"""Rig firmware emulator: the simulated rig behind the serial protocol or CAN frames.

A separate process (``maglev-rt emulate``, or ``python -m hal.emulator``; what it prints,
its transports and knobs: ``docs/serial-protocol.md``, section 7) or a thread
(:func:`run_emulator`, :class:`EmulatorThread`; python-can's ``virtual`` bus joins threads
of one process only) that plays the rig's microcontroller by the rules of sections 4 and
4a: every ``period_s`` it samples :class:`hal.sim.SimRig` (the nonlinear plant in real
time) and sends a SAMPLE, every ``status_period_s`` a STATUS; it applies every valid
COMMAND on receipt, takes its watchdog time from a CONFIG, enforces the watchdog, pairs
every COMMAND with the SAMPLE it names and prints the pairing figures at exit. The
options and fault knobs are :class:`EmulatorOptions`'; SIGTERM/SIGINT: clean exit 0.

Layout: :mod:`~hal.emulator.firmware` (the rules a rig's microcontroller follows),
:mod:`~hal.emulator.links` (pty and CAN transports, outgoing-frame faults),
:mod:`~hal.emulator.runner` (the loop, in a thread or a process) and
:mod:`~hal.emulator.cli` (``maglev-rt emulate``). The emulator is a rig-side program, not
a backend: it imports ``hal.base``, ``hal.protocol``, ``hal.sim`` and
``maglev_rt.control.plant`` only.
"""

from hal.emulator.cli import main
from hal.emulator.firmware import EXIT_DIED, AnswerPairing, EmulatorOptions, RigFirmware
from hal.emulator.links import FaultyTx
from hal.emulator.runner import EmulatorThread, run_emulator

__all__ = ["EXIT_DIED", "AnswerPairing", "EmulatorOptions", "EmulatorThread", "FaultyTx",
           "RigFirmware", "main", "run_emulator"]
