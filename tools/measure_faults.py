"""Measure the rehearsable faults for docs/faults.md: reason, time to the safe value, exit.

``python -m tools.measure_faults`` runs each ``[hal.sim] fault`` in virtual time (fault at
2 s of the default profile, noise-free unless said) and each emulator knob over the pty
with ``maglev-rt run`` (real time; the emulator boots levitating, ``--initial-y-v 0``, as
``tests/test_rig_faults.py`` starts it), and prints one markdown row per case.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "maglev_rt.cli"]

SIM = [("stuck", {}), ("stuck", {"hal.sim.noise_std_v": 0.01}), *((k, {}) for k in (
    "nan", "out_of_range", "stale", "invalid", "read_error", "write_error", "delay"))]
EMU = [
    ("--sensor-fault stuck --fault-after-s 2 --noise-std-v 0.01", 4.0),
    ("--sensor-fault stuck --fault-after-s 2", 4.0),
    ("--delay-s 0.01", 3.0),
    ("--sensor-fault delay --fault-after-s 2 --fault-delay-s 0.01", 4.0),
    ("--disarm-after-s 2", 4.0),
    ("--sensor-fault write_error --fault-after-s 2", 4.0),
    ("--sensor-fault nan --fault-after-s 2", 4.0),
    ("--stall-after-s 0", 4.0),
]


def sim_row(kind: str, over: dict) -> str:
    cfg = with_overrides(Config(), {"hal.sim.fault": kind, "hal.sim.fault_after_s": 2.0,
                                    **over})
    s = build_session(cfg, "virtual", 9.0)
    s.run()
    ev = s.supervisor.events
    t_f = next((e.t_s for e in ev if e.kind == "fault"), float("nan"))
    t_safe = next((e.t_s for e in ev if e.state_to == "safe"), float("nan"))
    extra = ", ".join(f"{k.split('.')[-1]} = {v}" for k, v in over.items())
    return (f"| sim {kind}{' (' + extra + ')' if extra else ''} | `fault = \"{kind}\"`, "
            f"`fault_after_s = 2` | `{s.supervisor.fault_reason[:60]}...` | fault at "
            f"{t_f - 2.0:+.3f} s, safe value at {t_safe - 2.0:+.3f} s, exit {s.exit_code} |")


def emu_row(flags: str, duration_s: float) -> str:
    tmp = Path(tempfile.mkdtemp())
    emu = subprocess.Popen([*EXE, "emulate", *flags.split(), "--initial-y-v", "0"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert emu.stdout is not None
    port = re.match(r"serial://(/\S+)$", emu.stdout.readline().strip())[1]  # type: ignore[index]
    cfg = tmp / "c.toml"
    cfg.write_text(f'[hal]\nbackend = "serial"\n[hal.serial]\nport = "{port}"\n'
                   f'[control]\nsocket_path = "{tmp / "s.sock"}"\n[telemetry]\n'
                   'enabled = false\n[reference]\nprofile = [{t_s = 0.0, r_v = 0.0},'
                   ' {t_s = 1.0, r_v = 0.2}]\n')
    r = subprocess.run([*EXE, "run", "--config", str(cfg), "--duration", str(duration_s),
                        "--quiet", "--stats-json", str(tmp / "s.json")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    emu.terminate()
    emu.communicate(timeout=10)
    d = json.loads((tmp / "s.json").read_text())
    ev = d["events"]
    f = next((e for e in ev if "fault:" in e), "")
    t_f = float(f.split("s ", 1)[0]) if f else float("nan")
    t_safe = next((float(e.split("s ", 1)[0]) for e in ev if "->safe" in e), float("nan"))
    reason = d["faults"][0] if d["faults"] else "none"
    return (f"| emulator `{flags}` | CLI | `{reason[:60]}...` | fault at {t_f:.3f} s, safe "
            f"value at {t_safe:.3f} s of the run, exit {r.returncode} |")


def main() -> None:
    for kind, over in SIM:
        print(sim_row(kind, over), flush=True)
    for flags, dur in EMU:
        print(emu_row(flags, dur), flush=True)


if __name__ == "__main__":
    main()
