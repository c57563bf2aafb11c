"""The three compiled pieces: the QP warm start's kernel (``maglev_rt/control/_qpkernel.c``),
the simulated rig's plant (``hal/_simplant.c``) and the loop's wait
(``maglev_rt/runtime/_wait.c``).

Everything else is in ``pyproject.toml``. The extensions are optional: without a C compiler
the install goes on and ``maglev_rt.control.qp_kernel`` uses its numpy twin,
``hal.sim_plant`` its Python twin and ``maglev_rt.runtime.clock`` one ``time.sleep`` per
slice (same answers, slower; ``make test`` then skips their own tests, naming the missing
compiler).
"""

from setuptools import Extension, setup

_FLAGS = ["-O3", "-std=c11", "-Wall", "-Wextra", "-Wno-missing-field-initializers"]

setup(ext_modules=[
    Extension("maglev_rt.control._qpkernel", sources=["maglev_rt/control/_qpkernel.c"],
              extra_compile_args=_FLAGS, optional=True),
    # the plant of the firmware's host build; no fused multiply-add: it must round exactly
    # as its Python reference (tests/plant_reference.py) does
    Extension("hal._simplant", sources=["hal/_simplant.c", "firmware/host/plant.c"],
              include_dirs=["firmware/host"], depends=["firmware/host/plant.h"],
              extra_compile_args=[*_FLAGS, "-ffp-contract=off"], optional=True),
    # the loop's wait in slices with the GIL released once (maglev_rt.runtime.clock)
    Extension("maglev_rt.runtime._wait", sources=["maglev_rt/runtime/_wait.c"],
              extra_compile_args=_FLAGS, optional=True),
])
