"""The one compiled piece: the QP warm start's kernel (``maglev_rt/control/_qpkernel.c``).

Everything else is in ``pyproject.toml``. The extension is optional: without a C compiler
the install goes on and ``maglev_rt.control.qp_kernel`` uses its numpy twin (same answers,
slower; ``make test`` then skips the kernel's own tests, naming the missing compiler).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension(
    "maglev_rt.control._qpkernel",
    sources=["maglev_rt/control/_qpkernel.c"],
    extra_compile_args=["-O3", "-std=c11", "-Wall", "-Wextra", "-Wno-missing-field-initializers"],
    optional=True,
)])
