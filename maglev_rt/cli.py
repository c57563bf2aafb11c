"""The ``maglev-rt`` command line: run, check-config, ctl, emulate, view, identify, tune,
tune-host, export.

Exit codes of ``run``: 0 normal stop, 2 configuration or usage error, 3 the device could
not start, 4 stopped on a fault.

One piece (over 450 lines): the subcommands' parsers and the order in which ``run`` brings
things up and down (socket, telemetry, session, device, loop, summary) are read together;
the work itself is in the packages below.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from maglev_rt import __version__
from maglev_rt.config import ConfigError, load_config

if TYPE_CHECKING:
    from maglev_rt.runtime.signals import StopSignals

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
  maglev-rt run --clock virtual --duration 15 --config docs/examples/prbs.toml --record prbs.rrd
  maglev-rt identify prbs.rrd --config-snippet rig.toml   fit K, i0 from that recording
  maglev-rt tune --grid N=10,20 M=2,4 rho=1,10   compare tunings in virtual time
  maglev-rt tune-host --snippet wait.toml         choose the loop's wait on this host
  maglev-rt export runs/20261215-101500.rrd --csv run.csv   one row per cycle (run writes
                                              runs/<start time>.rrd without --record)
  maglev-rt calibrate rig.toml --y-points 0.5:0.5,4:4 --u-points 2:-3,10:5   DAQ y and u
"""


_DEVICE_HELP = ("the device as a URL, overriding [hal] and its section: sim://?KEY=VALUE, "
                "serial:///dev/ttyACM0?baudrate=1000000, can://socketcan/can0?node_id=1, "
                "can://virtual/maglev, can://udp_multicast/239.74.163.2:43113 (between "
                "processes), comedi:///dev/comedi0?ai_channel=0 (query keys are "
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
                       "command or SIGINT/SIGTERM/SIGHUP arrives (land, then ramp to the safe "
                       "voltage; a second stop while landing ramps at once), or a fault (ramp "
                       "to the safe voltage, exit 4). A sphere resting on its support is "
                       "first lifted into the envelope (safety.start = 'capture').")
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
    r.add_argument("--quiet", action="store_true", help="no status line every "
                   "loop.status_interval_s (events, warnings and the summary still print)")
    r.add_argument("--log-format", choices=("text", "json"), default="text",
                   help="text lines for a person or journald (default), or one JSON object "
                   "per line for machines")
    rec = r.add_mutually_exclusive_group()
    rec.add_argument("--record", metavar="PATH.rrd", help="write the Rerun recording here "
                     "(missing directories are created)")
    rec.add_argument("--no-record", action="store_true", help="do not write a recording")

    c = sub.add_parser("check-config", help="validate a configuration and print it",
                       description="Print the effective configuration (exit 0) or every "
                       "problem with its key path (exit 2).")
    c.add_argument("path", nargs="?", help="configuration file (default: ./config.toml if "
                   "present, else the built-in defaults)")
    c.add_argument("--device", metavar="URL", help=_DEVICE_HELP)

    k = sub.add_parser("ctl", help="command a running daemon: status | setpoint V | "
                       "set KEY=VALUE | get KEY | stop",
                       add_help=False)
    k.add_argument("args", nargs=argparse.REMAINDER)

    e = sub.add_parser("emulate", help="emulate the rig's firmware (serial pty or CAN)",
                       add_help=False)
    e.add_argument("args", nargs=argparse.REMAINDER)

    v = sub.add_parser("view", help="serve Rerun's web viewer on loopback",
                       add_help=False)
    v.add_argument("args", nargs=argparse.REMAINDER)

    from maglev_rt.services.calibrate import add_calibrate_parser
    from maglev_rt.services.identify import add_identify_parser
    from maglev_rt.services.recording import add_export_parser
    from maglev_rt.services.tune import add_tune_parser
    from maglev_rt.services.tune_host import add_tune_host_parser

    add_identify_parser(sub)
    add_tune_parser(sub)
    add_tune_host_parser(sub)
    add_export_parser(sub)
    add_calibrate_parser(sub)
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
    from maglev_rt.config.rules import config_path_problems, offset_free_warning

    src = _config_path(path)
    cfg = _load(src, device)
    if cfg is None or _report(config_path_problems(cfg), src):
        return 2
    if (why := offset_free_warning(cfg)) is not None:
        print(f"maglev-rt: warning: {src or '<defaults>'}: {why}", file=sys.stderr)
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
    from maglev_rt.config.rules import setpoint_range

    cfg = session.cfg
    lo, hi = setpoint_range(cfg)

    def setpoint(r_v: float) -> str | None:
        if not math.isfinite(r_v) or not lo <= r_v <= hi:
            return (f"setpoint {r_v} V refused: must be within [{lo:g}, {hi:g}] V (the output "
                    "limits, and the safety envelope less safety.setpoint_margin_v = "
                    f"{cfg.safety.setpoint_margin_v:g} V)")
        from maglev_rt.runtime.supervisor import RUNNING

        if session.supervisor.state != RUNNING:
            return "setpoint refused: the controller is not running"
        session.reference.override_v = r_v
        return None

    return setpoint


def _device_text(cfg: Any) -> str:
    """The device in a few words, for the start-up line."""
    h = cfg.hal
    if h.backend == "sim":
        return "simulated rig"
    if h.backend == "serial":
        return f"serial rig on {h.serial.port} at {h.serial.baudrate} baud"
    if h.backend == "can":
        return f"CAN rig on {h.can.interface}:{h.can.channel} (node {h.can.node_id})"
    return f"DAQ card {h.daq.device}"


def _not_started_summary(reason: str, cfg: Any) -> dict[str, Any]:
    """The ``--stats-json`` of a run stopped before its device was opened."""
    return {"cycles": 0, "period_s": cfg.loop.period_s, "duration_s": 0.0,
            "final_state": "not_started", "stop_reason": reason, "faults": [],
            "events": [f"stop: {reason} before the device was opened (nothing was written)"]}


def _cmd_run(args: argparse.Namespace) -> int:
    """``run`` in its phases: check, build (socket, telemetry, session, device), start,
    run, report. SIGINT, SIGTERM and SIGHUP are a normal stop from the start on
    (:mod:`maglev_rt.runtime.signals`): one before the device is opened ends the run
    without opening it (exit 0); after that, the loop lands and ramps."""
    from maglev_rt.runtime.session import EXIT_USAGE
    from maglev_rt.runtime.signals import StopSignals
    from maglev_rt.services.output import Output

    with StopSignals() as stop:
        out = Output(args.log_format)
        cfg, duration_s = _check_run(args)
        if cfg is None:
            return EXIT_USAGE
        daemon = _Daemon(args, cfg, out)
        code = daemon.build(stop, duration_s)
        if code is not None:
            return code
        daemon.start(duration_s)
        return daemon.run()


class _Daemon:
    """What ``run`` brings up, in this order, and takes down (:func:`_cmd_run`)."""

    def __init__(self, args: argparse.Namespace, cfg: Any, out: Any) -> None:
        from maglev_rt.services.audit import Audit

        self.args = args
        self.cfg = cfg
        self.out = out
        self.real = args.clock == "real"
        self.audit = Audit()
        self.server: Any = None
        self.telemetry: Any = None
        self.session: Any = None
        self.rep: Any = None
        self.status_thread: Any = None
        self.retuner: Any = None

    def build(self, stop: StopSignals, duration_s: float | None) -> int | None:
        """The control socket, telemetry, the session, the device, in this order; the exit
        code when one fails or a stop came before the device was opened (what was open is
        closed), else None (stop requests then go to the loop)."""
        from maglev_rt.runtime.session import (
            EXIT_DEVICE,
            EXIT_OK,
            EXIT_USAGE,
            DeviceStartError,
            build_session,
        )
        from maglev_rt.services.telemetry import TelemetryError, open_telemetry

        args, real = self.args, self.real
        if real and not self._open_socket(stop):
            return EXIT_USAGE
        # Telemetry next, still before the device (opening it takes a second or two on a
        # busy machine, with a simulated sphere falling meanwhile): the writer sets up at
        # normal priority and the daemon waits for it (bounded) with nothing open; one that
        # does not start is a warning and counted loss, not a failed run. A virtual run is
        # over before anyone could connect: no live view for it.
        try:
            self.telemetry = open_telemetry(self.cfg, not real, args.record, args.no_record,
                                            cancel=lambda: bool(stop.reason),
                                            **({} if real else {"grpc": False}))
        except TelemetryError as e:
            return self._close(False, str(e), EXIT_USAGE)
        try:
            self.session = session = build_session(self.cfg, args.clock, duration_s,
                                                   open_device=False)
        except (DeviceStartError, ValueError) as e:
            return self._close(False, str(e), EXIT_DEVICE if isinstance(e, DeviceStartError)
                               else EXIT_USAGE)
        self.audit.attach(session)
        from maglev_rt.runtime.retune import Retuner

        self.retuner = Retuner(session)
        if self.telemetry is not None:
            self.telemetry.attach(session)
        if stop.reason:  # stopped before the device was opened: open nothing
            self.out.info(f"stop: {stop.reason} before the device was opened", kind="event")
            if args.stats_json:
                Path(args.stats_json).write_text(
                    json.dumps(_not_started_summary(stop.reason, self.cfg), indent=2) + "\n")
            return self._close(True, "", EXIT_OK)  # nothing was recorded
        try:
            session.open()
        except DeviceStartError as e:
            return self._close(True, str(e), EXIT_DEVICE)  # nothing left behind
        stop.attach(self.session.loop)  # a signal or ctl stop from now on (or since)
        return None

    def _open_socket(self, stop: StopSignals) -> bool:
        """The control socket comes first: a second daemon on the same socket is refused
        before it touches the device. Its callbacks see the session once it exists."""
        from maglev_rt.services.control_server import ControlSocketServer

        def status() -> dict[str, Any]:
            s = self.session
            return {**(_status_snapshot(s) if s is not None else {"state": "opening device"}),
                    **self.audit.status()}

        def setpoint(r_v: float) -> str | None:
            s = self.session
            return _setpoint_fn(s)(r_v) if s is not None else "setpoint refused: not running yet"

        def stop_cmd() -> None:
            stop.request("ctl stop command")  # remembered if the device is not open yet

        def set_key(key: str, value: Any) -> dict[str, Any] | str:
            r = self.retuner
            return r.set(key, value) if r is not None else f"set {key} refused: not running yet"

        def get_key(key: str) -> dict[str, Any] | str:
            r = self.retuner
            return r.get(key) if r is not None else f"get {key}: not running yet"

        server = ControlSocketServer(self.cfg.control.socket_path, status, setpoint, stop_cmd,
                                     audit_fn=self.audit.ctl, set_fn=set_key, get_fn=get_key)
        try:
            server.start()
        except OSError as e:
            self.out.error(f"control socket: {e}")
            return False
        self.server = server
        return True

    def _close(self, unlink: bool, error: str, code: int) -> int:
        """A run that does not start: print ``error``, abandon telemetry (with ``unlink``,
        its recording too), close the socket; returns ``code``."""
        if error:
            self.out.error(error)
        tel = self.telemetry
        if tel is not None:
            tel.abandon()
            if unlink and tel.record_path is not None:
                tel.record_path.unlink(missing_ok=True)
        if self.server is not None:
            self.server.close()
        return code

    def start(self, duration_s: float | None) -> None:
        """The real-time knobs, the start-up lines, the status thread."""
        from maglev_rt.runtime.rt import apply_realtime
        from maglev_rt.services.status import StatusThread

        lp = self.cfg.loop
        if self.real:
            self.rep = apply_realtime(lp.timer_slack_ns, lp.sched_fifo, lp.fifo_priority,
                                      lp.cpu_affinity, lp.mlockall, lp.gc_freeze,
                                      lp.switch_interval_s, lp.cpu_dma_latency_us)
            for w in self.rep.warnings:
                self.out.warning(w, kind="realtime")
        self._start_line(duration_s)
        self._telemetry_lines()
        if self.real:
            self.status_thread = StatusThread(self.session, self.audit, self.out,
                                              lp.status_interval_s,
                                              status_lines=not self.args.quiet)
            self.status_thread.start()

    def _start_line(self, duration_s: float | None) -> None:
        args, cfg, lp = self.args, self.cfg, self.cfg.loop
        src = _config_path(args.config)
        path = str(Path(src).resolve()) if src else None
        sock = self.server.path if self.server else None
        self.out.info(f"config {path or 'built-in defaults'}"
                      + (f" with --device {args.device}" if args.device else "") + "; device "
                      f"{_device_text(cfg)}; {args.clock} clock, period {lp.period_s * 1e3:g} ms"
                      + (f", {duration_s:g} s" if duration_s else ", until stopped")
                      + (f"; control socket {sock}" if sock else ""),
                      kind="start", config=path, backend=cfg.hal.backend,
                      device=_device_text(cfg), clock=args.clock, period_s=lp.period_s,
                      duration_s=duration_s, control_socket=sock)

    def _telemetry_lines(self) -> None:
        tel, out = self.telemetry, self.out
        if tel is not None and tel.writer_failed:
            out.warning("telemetry: off (the writer did not start; rows counted as dropped)",
                        kind="telemetry")
        elif tel is not None:
            out.info(f"telemetry: recording {tel.record_path or 'off'}", kind="telemetry",
                     record_path=str(tel.record_path) if tel.record_path else None)
            if tel.live_url:
                out.info(f"live view {tel.live_url} (open it with `rerun {tel.live_url}`, or "
                         "`maglev-rt view` for a browser)", kind="live_view",
                         live_url=tel.live_url)

    def run(self) -> int:
        """The loop, then everything it ran with taken down (:meth:`down`); the exit code.
        A stuck cycle ends the process from the watchdog's thread the same way."""
        try:
            self.session.run(on_stuck=lambda why: os._exit(self.report(self.down(False))))
        finally:
            tel_summary = self.down(True)
        return self.report(tel_summary)

    def down(self, release: bool) -> dict[str, Any] | None:
        """The status thread, the socket, the audit, telemetry (bounded: its close's
        timeout) and, with ``release``, the real-time knobs; the telemetry's summary."""
        from maglev_rt.runtime.rt import release_realtime

        if self.status_thread is not None:
            self.status_thread.stop()
        if self.server is not None:
            self.server.close()
        self.audit.scan(final=True)
        tel_summary = self.telemetry.close() if self.telemetry is not None else None
        if self.real and release:
            release_realtime(self.cfg.loop.gc_freeze, self.rep)
        return tel_summary

    def report(self, tel_summary: dict[str, Any] | None) -> int:
        """The pending events, ``--stats-json``, the summary lines; the exit code."""
        from maglev_rt.runtime.session import summarise
        from maglev_rt.services.audit import event_counts
        from maglev_rt.services.status import EventPrinter, summary_text

        session, out = self.session, self.out
        printer = (self.status_thread.events if self.status_thread is not None
                   else EventPrinter(session, out))
        printer.flush()
        summary = summarise(session)
        summary["event_counts"] = event_counts(session.supervisor.events)
        summary["ctl_status_polls"] = self.audit.polls
        if self.rep is not None:
            summary["realtime"] = {"applied": self.rep.applied, "warnings": self.rep.warnings}
        if tel_summary is not None:
            summary["telemetry"] = tel_summary
        if self.args.stats_json:  # first: the report below goes to a terminal that may be gone
            self._write_stats(summary)
        if tel_summary is not None:
            _telemetry_report(out, tel_summary)
        (out.error if summary["faults"] else out.info)(
            f"stopped: {summary['faults'][0] if summary['faults'] else summary['stop_reason']}",
            kind="summary", **summary)
        out.text(summary_text(summary))
        return int(session.exit_code)

    def _write_stats(self, summary: dict[str, Any]) -> None:
        stats_path = Path(self.args.stats_json)
        try:
            stats_path.parent.mkdir(parents=True, exist_ok=True)
            stats_path.write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as e:  # checked before the run; the disk may still fill up
            self.out.error(f"--stats-json {stats_path}: {e.strerror or e}")


def _telemetry_report(out: Any, t: dict[str, Any]) -> None:
    """The end-of-run telemetry line."""
    out.info(f"telemetry: {t['sent_rows']} rows sent, {t['dropped_rows']} dropped"
             + (f", {t['lost_rows']} lost " + ("to a write error" if t["recorded_rows"]
                    is not None else "(never confirmed by the writer)") if t["lost_rows"] else "")
             + (f", {t['errors']} errors (last: {t['last_error']})" if t["errors"] else "")
             + (f"; recording {t['record_path']}" if t["record_path"] else ""),
             kind="telemetry", **t)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``maglev-rt`` console script.

    A reader that goes away (``maglev-rt check-config FILE | head -1``) ends the command
    quietly with status 141 (128 + SIGPIPE, what a shell reports for a killed writer),
    whatever the subcommand; the daemon itself never stops for it (its printer drops the
    output instead).
    """
    from maglev_rt.services.output import open_closed_std_streams, silence_closed_stream

    open_closed_std_streams()
    try:
        return _main(argv)
    except BrokenPipeError:
        silence_closed_stream(sys.stdout)
        silence_closed_stream(sys.stderr)
        return 128 + signal.SIGPIPE


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("ctl", "emulate", "view"):  # their own parsers take the rest
        args = argparse.Namespace(command=argv[0], args=argv[1:])
    else:
        args = _parser().parse_args(argv)
    if args.command == "check-config":
        return cmd_check_config(args.path, args.device)
    if args.command == "run":
        return _cmd_run(args)
    if args.command in ("identify", "tune", "tune-host", "export", "calibrate"):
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
