"""The Python API for simulations and scripts: configure, run in virtual time, get arrays.

::

    from maglev_rt import api

    run = api.simulate(duration_s=2.0, controller={"prediction_horizon": 10},
                       reference={"profile": [{"t_s": 0.0, "r_v": 0.2}]})
    run.t_s, run.y_v, run.u_v          # numpy arrays, one value per cycle
    run.summary["rms_tracking_error_v"]

It runs :mod:`maglev_rt.runtime.session`, what ``maglev-rt run --clock virtual`` runs (no
telemetry, no control socket, no real-time settings: those belong to the daemon).
``docs/api-example.md`` describes :func:`configure`, :func:`simulate` and :class:`Run` and
reproduces the paper's figure 3a with them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from maglev_rt.config import Config, config_to_dict, load_config, parse_config
from maglev_rt.config.load import _apply
from maglev_rt.runtime.session import Session, build_session, summarise
from maglev_rt.runtime.supervisor import RUNNING, STATE_NAMES

__all__ = ["RUNNING", "STATE_NAMES", "Run", "configure", "simulate"]


def configure(config: Config | str | Path | None = None,
              overrides: dict[str, Any] | None = None, **sections: dict[str, Any]) -> Config:
    """A validated configuration.

    Parameters
    ----------
    config : a :class:`Config`, the path of a TOML file, or ``None`` for the built-in
        defaults.
    overrides : dotted keys to change, e.g. ``{"controller.rho": 10.0}``.
    sections : keyword sections, e.g. ``controller={"rho": 10.0}``,
        ``hal={"sim": {"noise_std_v": 0.01}}`` (nested tables as nested dicts).

    Raises
    ------
    ConfigError : every problem, each with its key path.
    """
    cfg = config if isinstance(config, Config) else load_config(config)
    changes = dict(overrides or {})
    for name, table in sections.items():
        changes.update(_dotted(name, table))
    if not changes:
        return cfg
    # unknown keys too: parse_config names them all
    return parse_config(_apply(changes, config_to_dict(cfg)), "<api>")


def _dotted(prefix: str, table: Any) -> dict[str, Any]:
    if not isinstance(table, dict):
        return {prefix: table}
    out: dict[str, Any] = {}
    for k, v in table.items():
        # a profile step is a dict too, but it sits in a list, so it stays a value here
        out.update(_dotted(f"{prefix}.{k}", v))
    return out


@dataclass
class Run:
    """One finished simulation.

    Attributes
    ----------
    session : the :class:`~maglev_rt.runtime.session.Session` that ran.
    summary : the run summary (the keys of ``--stats-json``).
    events : ``(t_s, kind, from_state, to_state, reason)`` of every supervisor event.

    Every statistics column is an attribute and an item, a ``(cycles,)`` float or int
    array: ``t_s`` (s), ``y_v``, ``r_v``, ``u_v``, ``u_cmd_v``, ``du_v`` (V),
    ``ydot_v_per_s`` (V/s), ``d_v`` (V), ``slack_v`` (V), ``qp_path``, ``qp_status``,
    ``qp_iters``, ``qp_us``, ``compute_us``, ``lateness_us``, ``state``, ``miss``, ...
    (see :attr:`columns`).
    """

    session: Session
    summary: dict[str, Any]

    @property
    def columns(self) -> tuple[str, ...]:
        """Names of the statistics columns."""
        return tuple(self.session.stats.col)

    def __getitem__(self, name: str) -> NDArray:
        if name not in self.session.stats.col:
            raise KeyError(f"no column {name!r}; columns: {', '.join(self.columns)}")
        return np.array(self.session.stats.retained(name))

    def __getattr__(self, name: str) -> NDArray:
        if name.startswith("_") or name in ("session", "summary"):
            raise AttributeError(name)
        try:
            return self[name]
        except KeyError as e:
            raise AttributeError(str(e)) from None

    def arrays(self) -> dict[str, NDArray]:
        """Every column as a dict of arrays (e.g. for ``numpy.savez`` or pandas)."""
        return {k: self[k] for k in self.columns}

    @property
    def events(self) -> list[tuple[float, str, str, str, str]]:
        return [(e.t_s, e.kind, e.state_from, e.state_to, e.reason)
                for e in self.session.supervisor.events]


def simulate(config: Config | str | Path | None = None, *, duration_s: float,
             overrides: dict[str, Any] | None = None, **sections: dict[str, Any]) -> Run:
    """Run the daemon's loop in virtual time against the simulated rig.

    Parameters
    ----------
    config, overrides, sections : as :func:`configure`.
    duration_s : simulated seconds of control before the normal stop (then the sphere is
        landed and the coil ramped to its safe value, as in the daemon; those cycles are
        in the arrays too: select ``state == api.RUNNING`` for "running";
        ``STATE_NAMES`` names every code).

    Returns
    -------
    Run : the arrays and the summary.

    Raises
    ------
    ConfigError : a bad configuration or override.
    ValueError : the configuration does not use the simulated rig.
    """
    cfg = configure(config, overrides, **sections)
    session = build_session(cfg, "virtual", duration_s)
    session.run()
    return Run(session, summarise(session))
