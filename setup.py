"""The build of pds's one compiled part, the control tick's kernel; everything else is declared
in pyproject.toml.

The kernel (server/control/_tick_kernel.c; server/control/tick_kernel.py says why it exists) reads
numpy arrays through numpy's C API, so it needs numpy's headers, whose folder only numpy itself
can tell: hence this file. It is optional: where it cannot be compiled (no C compiler), pds still
installs and the controller runs the kernel's numpy reference.
"""

import numpy
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "pds.server.control._tick_kernel",
            sources=["server/control/_tick_kernel.c"],
            include_dirs=[numpy.get_include()],
            # No fused multiply-add contraction: the law's scalar arithmetic then rounds as
            # its Python reference does (tests/server/test_tick_kernel.py).
            extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off"],
            optional=True,
        )
    ]
)
