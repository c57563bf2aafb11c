"""The ``maglev-rt`` command line: run, check-config, ctl, emulate, view, identify, tune,
export.

Exit codes of ``run``: 0 normal stop, 2 configuration or usage error, 3 the device could
not start, 4 stopped on a fault.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from maglev_rt import __version__
from maglev_rt.config import ConfigError, load_config

DEFAULT_CONFIG = "config.toml"

_EPILOG = """\
exit codes (run): 0 normal stop, 2 config/usage error, 3 device could not start,
4 stopped on a fault.

examples:
  maglev-rt run --duration 10                 simulated rig, real time, default config.toml
  maglev-rt run --clock virtual --duration 60 --stats-json stats.json
  maglev-rt check-config my-rig.toml
  maglev-rt ctl setpoint 0.3                  change the reference of the running daemon
  maglev-rt emulate                           play the rig's firmware on a pseudo-terminal;
                                              its first line is a URL for --device
  maglev-rt run --device serial:///dev/pts/3 --duration 6
  maglev-rt run --device "sim://?noise_std_v=0.01&k_scale=0.9"
  maglev-rt check-config --device can://socketcan/can0?node_id=1
  maglev-rt identify runs/prbs.rrd --config-snippet rig.toml   fit K, i0 from a recording
  maglev-rt tune --grid N=10,20 M=2,4 rho=1,10   compare tunings in virtual time
  maglev-rt export runs/run.rrd --csv run.csv one row per cycle
"""


_DEVICE_HELP = ("the device as a URL, overriding [hal] and its section: sim://?KEY=VALUE, "
                "serial:///dev/ttyACM0?baudrate=1000000, can://socketcan/can0?node_id=1, "
                "can://virtual/maglev, comedi:///dev/comedi0?ai_channel=0 (query keys are "
                "that section's config keys)")


def _config_path(arg: str | None) -> str | None:
    """The config file: the argument, else ./config.toml if present, else the defaults."""
    if arg:
        return arg
    return DEFAULT_CONFIG if Path(DEFAULT_CONFIG).exists() else None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="maglev-rt", description="Real-time MPC daemon for the Feedback Magnetic "
        "Levitation System.", epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("run", help="run the controller (default: simulated rig, real time)",
                       description="Run the control loop until the duration ends, a stop "
                       "command or SIGINT/SIGTERM arrives (land, then ramp to the safe "
                       "voltage), or a fault (ramp to the safe voltage, exit 4).")
    r.add_argument("--config", metavar="PATH", help="configuration file (default: "
                   "./config.toml if present, else the built-in defaults)")
    r.add_argument("--device", metavar="URL", help=_DEVICE_HELP)
    r.add_argument("--duration", metavar="S", help="stop normally after S seconds (a finite "
                   "number > 0, at most 30 days; default: run until stopped)")
    r.add_argument("--clock", choices=("real", "virtual"), default="real",
                   help="real time, or virtual time as fast as the CPU allows (simulated "
                   "rig only; default: real)")
    r.add_argument("--stats-json", metavar="PATH", help="write the run summary as JSON "
                   "(missing directories are created)")
    r.add_argument("--quiet", action="store_true", help="no status line every second")
    rec = r.add_mutually_exclusive_group()
    rec.add_argument("--record", metavar="PATH.rrd", help="write the Rerun recording here "
                     "(missing directories are created)")
    rec.add_argument("--no-record", action="store_true", help="do not write a recording")

    c = sub.add_parser("check-config", help="validate a configuration and print it",
                       description="Print the effective configuration (exit 0) or every "
                       "problem with its key path (exit 2).")
    c.add_argument("path", nargs="?", help="configuration file (default: ./config.toml)")
    c.add_argument("--device", metavar="URL", help=_DEVICE_HELP)

    k = sub.add_parser("ctl", help="command a running daemon: status | setpoint V | stop",
                       add_help=False)
    k.add_argument("args", nargs=argparse.REMAINDER)

    e = sub.add_parser("emulate", help="emulate the rig's firmware (serial pty or CAN)",
                       add_help=False)
    e.add_argument("args", nargs=argparse.REMAINDER)

    v = sub.add_parser("view", help="serve Rerun's web viewer on loopback",
                       add_help=False)
    v.add_argument("args", nargs=argparse.REMAINDER)

    from maglev_rt.services.identify import add_identify_parser
    from maglev_rt.services.recording import add_export_parser
    from maglev_rt.services.tune import add_tune_parser

    add_identify_parser(sub)
    add_tune_parser(sub)
    add_export_parser(sub)
    return p


def _load(path: str | None, device: str | None = None) -> Any:
    """The validated configuration (with ``--device`` applied), or ``None`` after printing
    every problem."""
    from maglev_rt.config.device_url import DeviceUrlError, load_with_device

    try:
        return load_config(path) if device is None else load_with_device(path, device)
    except (ConfigError, DeviceUrlError) as e:
        print(str(e), file=sys.stderr)
        return None


def _report(problems: list[Any], src: str | None) -> bool:
    """Print every problem (the config's with its file, the arguments' with ``maglev-rt
    run``); True when there was any."""
    for p in problems:
        where = "maglev-rt run" if p.path.startswith("--") else (src or "<defaults>")
        print(p.describe(where), file=sys.stderr)
    return bool(problems)


def cmd_check_config(path: str | None, device: str | None = None) -> int:
    """``check-config``: the effective configuration, or every problem (exit 2). The same
    checks as ``run`` (the configuration, and its paths against the machine)."""
    from maglev_rt.config import format_effective
    from maglev_rt.config.rules import config_path_problems

    src = _config_path(path)
    cfg = _load(src, device)
    if cfg is None or _report(config_path_problems(cfg), src):
        return 2
    source = (src or "the defaults") + (f" and --device {device}" if device else "")
    print(format_effective(cfg, source=source))
    return 0


def _check_run(args: argparse.Namespace) -> tuple[Any, float | None]:
    """Everything ``run`` is given, checked before anything opens: ``(cfg, duration_s)``,
    ``cfg`` None after printing every problem (config file and arguments at once)."""
    from maglev_rt.config import Config
    from maglev_rt.config.rules import parse_duration, run_problems

    src = _config_path(args.config)
    cfg = _load(src, args.device)
    kw = {"clock": args.clock, "duration": args.duration, "record": args.record,
          "no_record": args.no_record, "stats_json": args.stats_json}
    if cfg is None:  # the file's problems are printed; the arguments' follow
        _report([p for p in run_problems(Config(), **kw)
                 if p.path.startswith("--") and p.path != "--clock"], src)
        return None, None
    if _report(run_problems(cfg, **kw), src):
        return None, None
    return cfg, parse_duration(args.duration)[0]


class _StatusPrinter(threading.Thread):
    """Prints one status line per interval from the statistics ring (off the loop)."""

    def __init__(self, session: Any, interval_s: float) -> None:
        super().__init__(name="maglev-status", daemon=True)
        self.session = session
        self.interval_s = interval_s
        self.stop_event = threading.Event()

    def run(self) -> None:
        import numpy as np

        from maglev_rt.runtime.supervisor import STATE_NAMES

        s = self.session
        st = s.stats
        last = 0
        while not self.stop_event.wait(self.interval_s):
            n = st.count
            if n == 0:
                continue
            lo = max(last, n - st.capacity + 1)
            late = st.rows("lateness_us", lo, n)
            i = (n - 1) % st.capacity
            c = st.col
            p99 = float(np.percentile(late, 99)) if late.size else math.nan
            misses = int(s.loop.skipped_periods + s.monitor.counts[1:].sum())
            print(f"[{c['t_s'][i]:7.2f} s] {STATE_NAMES[int(c['state'][i])]:<9} "
                  f"y={c['y_v'][i]:+.3f} V r={c['r_v'][i]:+.3f} V u={c['u_v'][i]:+.3f} V "
                  f"late p99={p99:6.1f} us misses={misses}", flush=True)
            last = n


def _status_snapshot(session: Any) -> dict[str, Any]:
    """What ``ctl status`` shows (read from the ring, on the socket thread)."""
    from maglev_rt.runtime.supervisor import STATE_NAMES

    st = session.stats
    n = st.count
    out: dict[str, Any] = {"state": STATE_NAMES[session.supervisor.state], "cycles": n}
    if n:
        i = (n - 1) % st.capacity
        for k in ("t_s", "y_v", "r_v", "u_v", "ydot_v_per_s", "lateness_us", "compute_us"):
            out[k] = float(st.col[k][i])
    out["fault"] = session.supervisor.fault_reason
    out["skipped_periods"] = session.loop.skipped_periods
    return out


def _setpoint_fn(session: Any) -> Any:
    cfg = session.cfg
    lo = max(cfg.controller.y_min_v, cfg.safety.y_min_v)
    hi = min(cfg.controller.y_max_v, cfg.safety.y_max_v)

    def setpoint(r_v: float) -> str | None:
        if not math.isfinite(r_v) or not lo <= r_v <= hi:
            return (f"setpoint {r_v} V refused: must be within [{lo}, {hi}] V (the output "
                    "limits and the safety envelope)")
        from maglev_rt.runtime.supervisor import RUNNING

        if session.supervisor.state != RUNNING:
            return "setpoint refused: the controller is not running"
        session.reference.command(r_v)
        return None

    return setpoint


def cmd_run(args: argparse.Namespace) -> int:
    """``run``: the daemon."""
    from maglev_rt.runtime.rt import apply_realtime, release_realtime
    from maglev_rt.runtime.session import (
        EXIT_DEVICE,
        EXIT_USAGE,
        DeviceStartError,
        build_session,
        summarise,
    )

    cfg, duration_s = _check_run(args)
    if cfg is None:
        return EXIT_USAGE
    real = args.clock == "real"
    server = None
    printer = None
    lp = cfg.loop
    # The control socket comes first: a second daemon on the same socket is refused before
    # it touches the device. Its callbacks see the session once it exists.
    live: dict[str, Any] = {}
    if real:
        from maglev_rt.services.control_server import ControlSocketServer

        def status() -> dict[str, Any]:
            return _status_snapshot(live["s"]) if "s" in live else {"state": "opening device"}

        def setpoint(r_v: float) -> str | None:
            return live["setpoint"](r_v) if "s" in live else "setpoint refused: not running yet"

        def stop() -> None:
            if "s" in live:
                live["s"].loop.stop_request = "ctl stop command"

        server = ControlSocketServer(cfg.control.socket_path, status, setpoint, stop)
        try:
            server.start()
        except OSError as e:
            print(f"maglev-rt: control socket: {e}", file=sys.stderr)
            return EXIT_USAGE
    # Telemetry next, still before the device: the writer sets up at normal priority and
    # the daemon waits for it (bounded) with nothing open; one that does not start is a
    # warning and counted loss, not a failed run.
    from maglev_rt.services.telemetry import TelemetryError, open_telemetry

    try:
        telemetry = open_telemetry(cfg, not real, args.record, args.no_record)
    except TelemetryError as e:
        print(f"maglev-rt: {e}", file=sys.stderr)
        if server is not None:
            server.close()
        return EXIT_USAGE
    try:
        session = build_session(cfg, args.clock, duration_s)
    except (DeviceStartError, ValueError) as e:
        print(f"maglev-rt: {e}", file=sys.stderr)
        if telemetry is not None:
            telemetry.abandon()
        if server is not None:
            server.close()
        return EXIT_DEVICE if isinstance(e, DeviceStartError) else EXIT_USAGE
    live["setpoint"] = _setpoint_fn(session)
    live["s"] = session

    if telemetry is not None:
        telemetry.attach(session)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        session.loop.stop_request = f"signal {signal.Signals(signum).name}"

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if real and not args.quiet:
        printer = _StatusPrinter(session, lp.status_interval_s)
        printer.start()
    rep = None
    if real:
        rep = apply_realtime(lp.timer_slack_ns, lp.sched_fifo, lp.fifo_priority,
                             lp.cpu_affinity, lp.mlockall, lp.gc_freeze, lp.switch_interval_s)
        for w in rep.warnings:
            print(f"maglev-rt: warning: {w}", file=sys.stderr)
    if telemetry is not None and telemetry.writer_failed:
        print("maglev-rt: telemetry: off (the writer did not start; rows counted as dropped)",
              flush=True)
    elif telemetry is not None:
        print(f"maglev-rt: telemetry: recording {telemetry.record_path or 'off'}; live view "
              + (f"{telemetry.live_url} (rerun {telemetry.live_url}, or maglev-rt view)"
                 if telemetry.live_url else "off"), flush=True)
    print(f"maglev-rt: running {cfg.hal.backend} rig, {args.clock} clock, period "
          f"{lp.period_s * 1e3:g} ms" + (f", {duration_s:g} s" if duration_s else "")
          + (f"; control socket {server.path}" if server else ""), flush=True)
    tel_summary = None
    try:
        session.run()
    finally:
        if telemetry is not None:
            tel_summary = telemetry.close()
        if real:
            release_realtime(lp.gc_freeze)
        for sig, h in old.items():
            signal.signal(sig, h)
        if printer is not None:
            printer.stop_event.set()
        if server is not None:
            server.close()
    summary = summarise(session)
    if rep is not None:
        summary["realtime"] = {"applied": rep.applied, "warnings": rep.warnings}
    if tel_summary is not None:
        summary["telemetry"] = tel_summary
        print(f"maglev-rt: telemetry: {tel_summary['sent_rows']} rows sent, "
              f"{tel_summary['dropped_rows']} dropped"
              + (f", {tel_summary['lost_rows']} lost to a write error"
                 if tel_summary["lost_rows"] else "")
              + (f", {tel_summary['errors']} errors (last: {tel_summary['last_error']})"
                 if tel_summary["errors"] else "")
              + (f"; recording {tel_summary['record_path']}" if tel_summary["record_path"]
                 else ""), flush=True)
    for line in summary["events"]:
        print(f"maglev-rt: {line}")
    lat, cyc, qp = summary["lateness_us"], summary["cycle_us"], summary["qp_us"]
    s2c = summary["sample_to_command_us"]
    rms = summary["rms_tracking_error_v"]
    print(f"maglev-rt: {summary['cycles']} cycles in {summary['duration_s']:.2f} s, final state "
          f"{summary['final_state']}, faults: {summary['faults'] or 'none'}\n"
          f"  lateness us p50/p99/max {lat['p50']:.1f}/{lat['p99']:.1f}/{lat['max']:.1f}; "
          f"cycle us {cyc['p50']:.1f}/{cyc['p99']:.1f}/{cyc['max']:.1f}; "
          f"qp us {qp['p50']:.1f}/{qp['p99']:.1f}/{qp['max']:.1f}\n"
          f"  sample to command us p50/p99/max {s2c['p50']:.1f}/{s2c['p99']:.1f}/"
          f"{s2c['max']:.1f} ({summary['clock_source']} clock)\n"
          f"  qp paths {summary['qp_paths']}; deadline misses {summary['deadline_misses']}; "
          f"fallbacks {sum(summary['fallbacks'].values())}; rms tracking error "
          + (f"{rms * 1e3:.2f} mV" if rms is not None else "n/a"), flush=True)
    if args.stats_json:
        out = Path(args.stats_json)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as e:  # checked before the run; the disk may still fill up
            print(f"maglev-rt: --stats-json {out}: {e.strerror or e}", file=sys.stderr)
    return session.exit_code


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``maglev-rt`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("ctl", "emulate", "view"):  # their own parsers take the rest
        args = argparse.Namespace(command=argv[0], args=argv[1:])
    else:
        args = _parser().parse_args(argv)
    if args.command == "check-config":
        return cmd_check_config(args.path, args.device)
    if args.command == "run":
        return cmd_run(args)
    if args.command in ("identify", "tune", "export"):
        return int(args.main(args))
    if args.command == "ctl":
        from maglev_rt.services.control_client import ctl_main

        rest = list(args.args)
        cfg_path = None
        if "--config" in rest:
            i = rest.index("--config")
            cfg_path = rest[i + 1] if i + 1 < len(rest) else None
            del rest[i:i + 2]
        cfg = _load(_config_path(cfg_path))
        if cfg is None:
            return 2
        return ctl_main(rest, cfg.control.socket_path)
    if args.command == "emulate":
        from hal.emulator import main as emulate_main

        return emulate_main(list(args.args))
    if args.command == "view":
        from maglev_rt.services.viewer import main as view_main

        return view_main(list(args.args))
    return 2


if __name__ == "__main__":
    sys.exit(main())
