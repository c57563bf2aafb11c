"""The three compiled pieces: the QP warm start's walk (``maglev_rt/control/_qpkernel.c``),
the simulated rig's plant (``hal/_simplant.c``) and the loop's wait
(``maglev_rt/runtime/_wait.c``).

Everything else is in ``pyproject.toml``. The extensions are required (``docs/architecture.md``,
"Native code"): an install without a working C compiler stops with one message saying what to
install, instead of a daemon that would miss its deadlines on slower Python twins.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_FLAGS = ["-O3", "-std=c11", "-Wall", "-Wextra", "-Wno-missing-field-initializers"]
_NEEDS = ("maglev-rt compiles three small C extensions and needs a C compiler and the Python "
          "headers: on Debian or Ubuntu `apt-get install gcc python3-dev` (Fedora: `dnf "
          "install gcc python3-devel`), then install again")


class _BuildExt(build_ext):
    """``build_ext`` whose failure names what to install (not only the compiler's error)."""

    def run(self) -> None:
        try:
            super().run()
        except Exception as e:
            raise SystemExit(f"error: {e}\n{_NEEDS}") from e

    def build_extension(self, ext: Extension) -> None:
        try:
            super().build_extension(ext)
        except Exception as e:
            raise SystemExit(f"error: building {ext.name} failed: {e}\n{_NEEDS}") from e


setup(cmdclass={"build_ext": _BuildExt}, ext_modules=[
    Extension("maglev_rt.control._qpkernel", sources=["maglev_rt/control/_qpkernel.c"],
              extra_compile_args=_FLAGS),
    # the plant of the firmware's host build; no fused multiply-add: it must round exactly
    # as its Python reference (tests/plant_reference.py) does
    Extension("hal._simplant", sources=["hal/_simplant.c", "firmware/host/plant.c"],
              include_dirs=["firmware/host"], depends=["firmware/host/plant.h"],
              extra_compile_args=[*_FLAGS, "-ffp-contract=off"]),
    # the loop's wait in slices with the GIL released once (maglev_rt.runtime.clock)
    Extension("maglev_rt.runtime._wait", sources=["maglev_rt/runtime/_wait.c"],
              extra_compile_args=_FLAGS),
])
