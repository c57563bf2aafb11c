"""One URL names the device: ``--device URL`` sets ``hal.backend`` and its section.

The forms are :data:`ACCEPTED_FORMS` (README, "Device URL"). The path is the section's
device key (``hal.serial.port``, ``hal.daq.device``; for CAN ``hal.can.interface`` and
``hal.can.channel``), the query keys are that section's other keys: each value is converted
to its key's type, then validated like the same key in a file. A URL of no accepted form
raises :class:`DeviceUrlError` (its message lists the forms); a bad value
:class:`~maglev_rt.config.ConfigError` with its key path.
"""

from __future__ import annotations

import dataclasses
import typing
import urllib.parse
from pathlib import Path
from typing import Any

from maglev_rt.config.load import ConfigError, load_config
from maglev_rt.config.schema import CanConfig, Config, DaqConfig, SerialConfig, SimConfig

#: The accepted forms, one line each, as shown in the error message and ``--help``.
ACCEPTED_FORMS = (
    "sim://[?KEY=VALUE&...]                   e.g. sim://?noise_std_v=0.01&k_scale=0.9",
    "serial://PATH[?KEY=VALUE&...]            e.g. serial:///dev/ttyACM0?baudrate=1000000",
    "can://INTERFACE/CHANNEL[?KEY=VALUE&...]  e.g. can://socketcan/can0?node_id=1,"
    " can://virtual/maglev",
    "comedi://PATH[?KEY=VALUE&...]            e.g. comedi:///dev/comedi0?ai_channel=0",
)

#: URL scheme -> (backend, schema section).
_SCHEMES: dict[str, tuple[str, type]] = {
    "sim": ("sim", SimConfig),
    "serial": ("serial", SerialConfig),
    "can": ("can", CanConfig),
    "comedi": ("daq", DaqConfig),
}


class DeviceUrlError(ValueError):
    """``--device`` is not one of :data:`ACCEPTED_FORMS` (the message lists them)."""

    def __init__(self, url: str, why: str) -> None:
        self.url = url
        self.why = why
        forms = "\n".join(f"  {f}" for f in ACCEPTED_FORMS)
        super().__init__(f"--device {url!r}: {why}\naccepted forms (query keys are the keys "
                         f"of that backend's [hal.<backend>] section):\n{forms}")


def _typed(tp: Any, text: str) -> Any:
    """``text`` as a value of ``tp`` when it reads as one; else the text itself (the
    validator then names the key and the expected type)."""
    if tp is bool:
        return {"true": True, "false": False}.get(text.lower(), text)
    try:
        return tp(text) if tp in (int, float) else text
    except ValueError:
        return text


def parse_device_url(url: str) -> dict[str, Any]:
    """The dotted configuration changes ``url`` stands for (``{"hal.backend": ...}``).

    Raises
    ------
    DeviceUrlError
        If ``url`` is not one of :data:`ACCEPTED_FORMS` or names a key its section does
        not have.
    """
    if "://" not in url:
        raise DeviceUrlError(url, "not a URL (expected SCHEME://...)")
    parts = urllib.parse.urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in _SCHEMES:
        raise DeviceUrlError(url, f"unknown scheme {parts.scheme!r} (expected one of "
                             + ", ".join(f"{s}://" for s in _SCHEMES) + ")")
    if parts.fragment:
        raise DeviceUrlError(url, f"unexpected fragment '#{parts.fragment}'")
    backend, section = _SCHEMES[scheme]
    prefix = f"hal.{backend}"
    changes: dict[str, Any] = {"hal.backend": backend}
    path = urllib.parse.unquote(parts.netloc + parts.path)
    if scheme == "sim":
        if path:
            raise DeviceUrlError(url, f"sim:// takes no path (got {path!r})")
    elif scheme == "can":
        iface, _, channel = path.partition("/")
        if not iface or not channel or "/" in channel:
            raise DeviceUrlError(url, "can:// needs INTERFACE/CHANNEL "
                                 "(e.g. can://socketcan/can0)")
        changes[f"{prefix}.interface"] = iface
        changes[f"{prefix}.channel"] = channel
    else:
        if not parts.path:
            raise DeviceUrlError(url, f"{scheme}:// needs a device path (e.g. "
                                 + ("serial:///dev/ttyACM0)" if scheme == "serial"
                                    else "comedi:///dev/comedi0)"))
        if parts.netloc:
            raise DeviceUrlError(url, f"{scheme}:// takes a path, not a host "
                                 f"({parts.netloc!r}); write three slashes: "
                                 f"{scheme}:///dev/...")
        changes[f"{prefix}.{'port' if scheme == 'serial' else 'device'}"] = path
    try:
        query = urllib.parse.parse_qsl(parts.query, keep_blank_values=True,
                                       strict_parsing=bool(parts.query))
    except ValueError:
        raise DeviceUrlError(url, f"malformed query {parts.query!r} "
                             "(expected KEY=VALUE&KEY=VALUE)") from None
    hints = typing.get_type_hints(section)
    fields = [f.name for f in dataclasses.fields(section)]
    unknown = [name for name, _ in query if name not in fields]
    if unknown:
        raise DeviceUrlError(url, "unknown query key " + ", ".join(map(repr, unknown))
                             + f" (the keys of [{prefix}]: " + ", ".join(fields) + ")")
    for name, text in query:
        dotted = f"{prefix}.{name}"
        if dotted in changes:
            raise DeviceUrlError(url, f"key {name!r} given twice (or also in the path)")
        changes[dotted] = _typed(hints[name], text)
    return changes


def load_with_device(path: str | Path | None, url: str) -> Config:
    """The configuration file ``path`` (``None``: the defaults) with ``url`` applied before
    the one validation (so the file's cross-key rules see the URL's backend).

    Raises
    ------
    DeviceUrlError
        If ``url`` is not one of :data:`ACCEPTED_FORMS`.
    ConfigError
        If the file or a value of the URL fails its checks (every problem, key paths).
    """
    return load_config(path, parse_device_url(url))


__all__ = ["ACCEPTED_FORMS", "ConfigError", "DeviceUrlError", "load_with_device",
           "parse_device_url"]
