"""hal.registry: lazy imports, unknown names, missing dependencies."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hal import registry
from hal.base import Device, HalDependencyError, HalError
from hal.registry import UnknownBackendError, load_backend


@pytest.mark.parametrize("name", ["sim", "serial", "can"])
def test_load_backend_returns_device_class(name: str) -> None:
    cls = load_backend(name)
    assert issubclass(cls, Device)
    assert cls.name == name


def test_every_entry_is_module_colon_class() -> None:
    for name, target in registry.BACKENDS.items():
        module, sep, cls = target.partition(":")
        assert sep and module.startswith("hal.") and cls, name


def test_unknown_name_suggests_near_miss() -> None:
    with pytest.raises(UnknownBackendError, match="did you mean 'serial'") as ei:
        load_backend("seriel")
    assert isinstance(ei.value, HalError) and isinstance(ei.value, LookupError)
    assert "sim" in str(ei.value) and "can" in str(ei.value)


def test_missing_dependency_names_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(sys.modules, "hal.serial", raising=False)
    monkeypatch.setitem(sys.modules, "serial", None)  # pyserial "not installed"
    with pytest.raises(HalDependencyError, match="pip install pyserial") as ei:
        load_backend("serial")
    assert isinstance(ei.value, ImportError)
    # The other backends are unaffected.
    assert load_backend("sim").name == "sim"


def test_missing_third_party_module(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    (tmp_path / "fake_backend_mod.py").write_text("import no_such_vendor_driver_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(registry.BACKENDS, "fake", "fake_backend_mod:FakeRig")
    with pytest.raises(HalDependencyError, match="no_such_vendor_driver_xyz"):
        load_backend("fake")


def test_missing_backend_module(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "ghost", "hal.no_such_backend:GhostRig")
    with pytest.raises(HalDependencyError, match=r"hal\.no_such_backend is not installed"):
        load_backend("ghost")


def test_entry_that_is_not_a_device(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(registry.BACKENDS, "proto", "hal.protocol:StreamDecoder")
    with pytest.raises(HalDependencyError, match=r"not a hal\.base\.Device subclass"):
        load_backend("proto")


def test_available_backends_here() -> None:
    assert {"sim", "serial", "can", "daq"} <= set(registry.BACKENDS)
    for name in ("sim", "serial", "can"):
        assert issubclass(load_backend(name), Device)


def test_importing_the_registry_imports_no_backend() -> None:
    code = (
        "import sys, hal.registry; "
        "print(sorted(m for m in ('hal.sim', 'hal.serial', 'hal.can', 'hal.daq', 'can', "
        "'serial') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
