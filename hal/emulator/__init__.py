"""Rig firmware emulator: the simulated rig behind the serial protocol or CAN frames.

A separate process (``maglev-rt emulate``, or ``python -m hal.emulator``) or
a thread (:func:`run_emulator`, :class:`EmulatorThread`) that plays the rig's
microcontroller: every ``period_s`` it samples :class:`hal.sim.SimRig` (the nonlinear
plant in real time, ``time.monotonic_ns``) and sends a SAMPLE; every
``status_period_s`` a STATUS; it applies every valid COMMAND on receipt, takes its
watchdog time from a CONFIG (reported back in STATUS ``watchdog_ms``), enforces the
rig-side watchdog, and pairs every COMMAND with the SAMPLE it names: the exact
sample-to-command latency (that SAMPLE sent to the COMMAND received:
:meth:`EmulatorStats.sample_to_command_us`, printed at exit as ``sample_to_command_us
p50 .. p99 .. max ..``), the sample age (from its sampling instant, ``sample_age_us``)
and the duplicate, stale and reordered answers (in STATUS, on CAN in RigTiming, and in
the exit summary's ``answers`` line).

Transports
----------
* serial (default): it creates a pty pair, puts it in raw mode, and prints as its first
  line of stdout, flushed, the URL ``maglev-rt run --device`` takes:
  ``serial:///dev/pts/5`` (``--print pty`` prints the older ``PTY /dev/pts/5``).
* CAN: ``--can-interface socketcan --can-channel vcan0`` (any python-can interface);
  prints ``can://socketcan/vcan0?node_id=1`` (``--print pty``: ``CAN socketcan/vcan0
  node 1``). python-can's ``virtual`` bus joins threads of
  one process only, so for it run the emulator in a thread of the host process
  (:class:`EmulatorThread` with ``transport="can"``).

Firmware rules (``docs/serial-protocol.md``, "Watchdog")
--------------------------------------------------------
* Until the first valid COMMAND the coil holds its initial input (``initial_u_v``,
  default the equilibrium input at ``initial_y_v``, or the coil off, -3 V, with the
  sphere on its support: ``--initial-y-v`` equal to ``--floor-y-v``) and, by default
  (``hold_until_command``), the sphere is held at ``initial_y_v``: the physics starts
  with the first command, as an operator holds the sphere until the controller runs
  (the paper's runs start at rest at y = 0 with u = u_bar).
* COMMAND with ``FLAG_CMD_ARM``: apply ``u`` (the simulated driver saturates it to
  [-3, 5] V and slews it at 50 V/s); without it: drive the safe value -3 V (disarmed).
* Watchdog: once a first valid COMMAND arrived, if none arrives for ``watchdog_s`` (or
  the ``watchdog_ms`` of the last valid CONFIG)
  (checked every sample period, so it trips within ``watchdog_s + period_s``) the rig
  drives the coil to the safe value by itself, latches ``FLAG_WATCHDOG`` (in every
  SAMPLE and STATUS, and sends a STATUS at once) and ignores commands until one carries
  ``FLAG_CMD_CLEAR_WATCHDOG``.

Fault knobs (outgoing frames; deterministic with ``seed``)
---------------------------------------------------------
``corrupt_rate`` (fraction of frames with one byte XOR-ed with a random non-zero
mask), ``drop_rate`` (fraction of frames not sent), ``delay_s`` (every frame sent that
much later), ``stall_after_s`` (after that time it neither sends nor reads commands; the
physics and the watchdog keep running, so the coil goes safe), ``die_after_s`` (the
process exits at once with :data:`EXIT_DIED`, no cleanup; in a thread the link is
closed and :func:`run_emulator` returns :data:`EXIT_DIED`). SIGTERM/SIGINT: clean exit 0.

Layout: :mod:`~hal.emulator.firmware` (the rules a rig's microcontroller follows),
:mod:`~hal.emulator.links` (pty and CAN transports, outgoing-frame faults),
:mod:`~hal.emulator.runner` (the loop, in a thread or a process) and
:mod:`~hal.emulator.cli` (``maglev-rt emulate``). The emulator is a rig-side program, not
a backend: it imports ``hal.base``, ``hal.protocol``, ``hal.sim`` and
``maglev_rt.control.plant`` only.
"""

from hal.emulator.cli import build_parser, main, options_from_args
from hal.emulator.firmware import (
    EXIT_DIED,
    FW_VERSION,
    AnswerPairing,
    EmulatorOptions,
    RigFirmware,
)
from hal.emulator.links import CanBusLink, FaultyTx, Link, SerialPtyLink
from hal.emulator.runner import EmulatorStats, EmulatorThread, run_emulator

__all__ = [
    "EXIT_DIED", "FW_VERSION", "AnswerPairing", "CanBusLink", "EmulatorOptions", "EmulatorStats",
    "EmulatorThread", "FaultyTx", "Link", "RigFirmware", "SerialPtyLink", "build_parser",
    "main", "options_from_args", "run_emulator",
]
