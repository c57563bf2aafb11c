"""Backend registry: name -> ``"module:Class"``, imported only when chosen.

python-can's habit (``can/interfaces/__init__.py``): a backend whose optional library
or driver is missing breaks only itself, with a :class:`~hal.base.HalDependencyError`
that names what to install; importing this module imports no backend.
"""

from __future__ import annotations

import difflib
import importlib

from hal.base import Device, HalDependencyError, HalError

#: Backend name -> ``"module:Class"``.
BACKENDS: dict[str, str] = {
    "sim": "hal.sim:SimRig",
    "serial": "hal.serial:SerialRig",
    "can": "hal.can:CanRig",
    "daq": "hal.daq:DaqRig",
}

#: What to install when a backend's import fails, by the missing top-level module.
INSTALL_HINTS: dict[str, str] = {
    "numpy": "pip install numpy",
    "serial": "pip install pyserial",
    "can": "pip install python-can",
    "comedi": "apt-get install python3-comedilib (Debian) or libcomedi0 for the ctypes binding",
}


class UnknownBackendError(HalError, LookupError):
    """The configured backend name is not in :data:`BACKENDS`."""


def load_backend(name: str) -> type[Device]:
    """Import and return the :class:`~hal.base.Device` subclass registered as ``name``.

    Raises
    ------
    UnknownBackendError
        ``name`` is not registered (the message lists the names, and the near miss).
    HalDependencyError
        The backend's module or one of its dependencies cannot be imported (the message
        names the missing module and what to install), or the entry does not name a
        ``Device`` subclass.
    """
    target = BACKENDS.get(name)
    if target is None:
        close = difflib.get_close_matches(name, BACKENDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise UnknownBackendError(
            f"unknown HAL backend {name!r}{hint} (known: {', '.join(BACKENDS)})"
        )
    module_name, _, class_name = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        missing = getattr(e, "name", None) or "?"
        top = missing.split(".")[0]
        if missing == module_name:
            msg = f"HAL backend {name!r}: its module {module_name} is not installed"
        else:
            how = INSTALL_HINTS.get(top, f"pip install {top}")
            msg = f"HAL backend {name!r} needs the module {missing!r}: {how} ({e})"
        raise HalDependencyError(msg) from e
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, Device)):
        raise HalDependencyError(
            f"HAL backend {name!r}: {target} is not a hal.base.Device subclass"
        )
    return cls
