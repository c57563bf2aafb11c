"""``maglev-rt emulate`` (``python -m hal.emulator``): the command line of the emulator."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import threading
from collections.abc import Sequence

from hal.emulator.firmware import EXIT_DIED, LINK_MODELS, EmulatorOptions, RigFirmware
from hal.emulator.links import CanBusLink, SerialPtyLink
from hal.emulator.runner import EmulatorStats, run_emulator
from hal.sim import FAULT_KINDS


def build_parser() -> argparse.ArgumentParser:
    """The CLI of ``python -m hal.emulator`` / ``maglev-rt emulate``."""
    d = EmulatorOptions()
    p = argparse.ArgumentParser(
        prog="maglev-rt emulate",
        description="Emulate the rig's firmware (simulated plant) on a pty or a CAN bus. "
        "The first stdout line is a URL that `maglev-rt run --device` accepts as it is.",
    )
    g = p.add_argument_group("rig")
    g.add_argument("--period-s", type=float, default=d.period_s, help="sample period (s)")
    g.add_argument("--watchdog-s", type=float, default=d.watchdog_s,
                   help="no valid command for this long -> coil to -3 V, latched (s)")
    g.add_argument("--status-period-s", type=float, default=d.status_period_s,
                   help="STATUS period (s)")
    g.add_argument("--noise-std-v", type=float, default=d.noise_std_v, help="sensor noise (V)")
    g.add_argument("--k-scale", type=float, default=d.k_scale, help="plant K multiplier")
    g.add_argument("--seed", type=int, default=d.seed, help="seed of noise and fault knobs")
    g.add_argument("--initial-y-v", type=float, default=d.initial_y_v,
                   help="initial y (V; default: the sphere on its support at --floor-y-v, "
                   "the coil off, as a rig boots; 0 starts levitating at u_bar)")
    g.add_argument("--floor-y-v", type=float, default=d.floor_y_v,
                   help="sensor reading with the sphere on its support (V)")
    g.add_argument("--initial-u-v", type=float, default=None,
                   help="coil input before the first command (V; default -3 V (coil off) "
                   "with the sphere on its support, u_bar with another --initial-y-v)")
    g.add_argument("--no-hold", action="store_true",
                   help="start the physics at boot instead of at the first command")
    g.add_argument("--duration-s", type=float, default=None, help="exit 0 after this long")
    f = p.add_argument_group("faults")
    f.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="fraction of outgoing frames with one corrupted byte")
    f.add_argument("--drop-rate", type=float, default=0.0,
                   help="fraction of outgoing frames dropped")
    f.add_argument("--delay-s", type=float, default=0.0, help="latency added to every frame")
    f.add_argument("--stall-after-s", type=float, default=None,
                   help="stop sending and answering after this long")
    f.add_argument("--die-after-s", type=float, default=None,
                   help=f"exit abruptly (status {EXIT_DIED}) after this long")
    f.add_argument("--disarm-after-s", type=float, default=None,
                   help="disable the rig locally after this long (enable switch off: coil"
                   " safe, not armed, commands ignored)")
    f.add_argument("--reboot-at-s", type=float, default=None,
                   help="reboot this long after the first command: silent 10 ms, then counters"
                   " and clock from 0")
    f.add_argument("--clock-step-at-s", type=float, default=None,
                   help="step the rig's clock by --clock-step-s this long after the first command")
    f.add_argument("--clock-step-s", type=float, default=d.clock_step_s,
                   help="size of that step (s; negative: back)")
    f.add_argument("--sensor-fault", choices=FAULT_KINDS, default=None, metavar="KIND",
                   help="inject a sensor/driver fault: " + ", ".join(FAULT_KINDS)
                   + " (docs/faults.md)")
    f.add_argument("--fault-after-s", type=float, default=d.fault_after_s,
                   help="start of --sensor-fault, s after the first command")
    f.add_argument("--fault-duration-s", type=float, default=None,
                   help="length of --sensor-fault, s (default: for good)")
    f.add_argument("--fault-value-v", type=float, default=None,
                   help="reading of a stuck or out_of_range sensor (V; default: the last"
                   " reading / 11 V)")
    f.add_argument("--fault-delay-s", type=float, default=d.fault_delay_s,
                   help="age of the samples of --sensor-fault delay (s)")
    c = p.add_argument_group("transport (default: serial protocol on a new pty)")
    c.add_argument("--can-interface", default=None,
                   help="serve CAN frames on this python-can interface (e.g. socketcan)")
    c.add_argument("--can-channel", default=None, help="python-can channel (e.g. vcan0; "
                   "udp_multicast: GROUP[:PORT], e.g. 239.74.163.2:43113)")
    c.add_argument("--can-bitrate", type=int, default=None, help="CAN bit rate (bit/s)")
    c.add_argument("--link", choices=LINK_MODELS, default=d.link,
                   help="serial: how rig -> host bytes reach the host: at once (ideal), at"
                   " the line rate (uart), through an FTDI chip with a 16 or 1 ms latency"
                   " timer (ftdi16, ftdi1: 62-byte packets), on 1 ms USB frames (usb-fs)")
    c.add_argument("--baudrate", type=int, default=d.baudrate,
                   help="line rate of --link uart/ftdi16/ftdi1, bit/s (8N1)")
    c.add_argument("--node-id", type=int, default=1,
                   help="CAN node ID (1..12: IDs 0x680 + 8 (node - 1) + 0..5)")
    c.add_argument("--print", dest="print_format", choices=("url", "pty"), default="url",
                   help="first stdout line: a URL for `maglev-rt run --device` "
                   "(serial:///dev/pts/N, can://INTERFACE/CHANNEL?node_id=N; the default), "
                   "or the older 'PTY /dev/pts/N'")
    return p


def options_from_args(args: argparse.Namespace) -> EmulatorOptions:
    """The :class:`EmulatorOptions` of parsed CLI arguments (each flag is the field of its
    name; ``--no-hold`` clears ``hold_until_command``)."""
    names = {f.name for f in dataclasses.fields(EmulatorOptions)}
    given = {k: v for k, v in vars(args).items() if k in names}
    return EmulatorOptions(**given, hold_until_command=not args.no_hold)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the emulator process; returns the exit status (0, 1 on open errors, 2 usage)."""
    parser = build_parser()
    args = parser.parse_args(None if argv is None else list(argv))
    opts = options_from_args(args)
    problems = opts.problems()
    if (args.can_interface is None) != (args.can_channel is None):
        problems.append("--can-interface and --can-channel go together")
    if args.can_interface is not None and args.link != "ideal":
        problems.append(f"--link {args.link} models a serial link; CAN takes --link ideal")
    if problems:
        parser.error("; ".join(problems))
    try:
        firmware = RigFirmware(opts)
    except ValueError as e:
        parser.error(str(e))
    link: SerialPtyLink | CanBusLink
    try:
        if args.can_interface is not None:
            link = CanBusLink(
                args.can_interface, args.can_channel, args.can_bitrate, args.node_id
            )
        else:
            link = SerialPtyLink()
    except Exception as e:
        print(f"emulate: cannot open the transport: {e}", file=sys.stderr)
        return 1
    if args.can_interface == "virtual":
        print("emulate: warning: python-can's virtual bus joins threads of this process only;"
              " no other process can reach this rig", file=sys.stderr)
    print(link.url if args.print_format == "url" else link.description, flush=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stats = EmulatorStats()
    code = run_emulator(
        link, opts, stop=stop, firmware=firmware, stats=stats,
        on_die=lambda: os._exit(EXIT_DIED),
        log=lambda line: print(f"emulate: {line}", file=sys.stderr, flush=True),
    )
    tx = stats.tx
    lat, age = stats.quantiles_us(stats.latency_ns), stats.quantiles_us(stats.age_ns)
    p = firmware.pairing
    print(
        f"emulate: exit {code}: {stats.samples} samples, {stats.commands} commands "
        f"({stats.command_streams} command streams), "
        f"{firmware.watchdog_trips} watchdog trips, {stats.overruns} overruns"
        + (f", tx dropped {tx.dropped} corrupted {tx.corrupted}" if tx else "")
        + (f", link {tx.model.kind}: {tx.model.releases} releases" if tx and tx.model else "")
        + f"\nemulate: sample_to_command_us p50 {lat['p50']:.1f} p99 {lat['p99']:.1f} "
        f"max {lat['max']:.1f} ({lat['count']} commands)"
        f"\nemulate: sample_age_us p50 {age['p50']:.1f} p99 {age['p99']:.1f} "
        f"max {age['max']:.1f}"
        f"\nemulate: answers {p.paired} paired, {p.duplicate} duplicate, {p.stale} stale, "
        f"{p.reordered} reordered",
        file=sys.stderr,
    )
    return code

