"""Builds the optional compiled parts: the control step (rcmsnake.control._compiled) and the
sweep planner's inner loops (rcmsnake.planning._sweep) and collision-aware reach's search
(rcmsnake.planning._collision).

Everything else is configured in pyproject.toml. The extension is ``optional``: where it
cannot be built (no C compiler), the package installs without it and the controller runs
its Python path, with the same results.
"""

import numpy
from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class _BuildExt(build_ext):
    """Adds the flags the kernel's bit-for-bit agreement with the Python path needs."""

    def build_extensions(self):
        if self.compiler.compiler_type == "msvc":
            flags = ["/O2", "/fp:precise"]
        else:
            # No fused multiply-adds: each product is rounded as in Python.
            flags = ["-O2", "-ffp-contract=off", "-fno-fast-math"]
        for ext in self.extensions:
            ext.extra_compile_args = flags + list(ext.extra_compile_args or [])
        super().build_extensions()


setup(
    ext_modules=[
        Extension(
            "rcmsnake.control._compiled",
            ["src/rcmsnake/control/_compiled.c"],
            include_dirs=[numpy.get_include()],
            optional=True,
        ),
        # The sweep planner's inner loops (each has its Python path too).
        Extension("rcmsnake.planning._sweep", ["src/rcmsnake/planning/_sweep.c"], optional=True),
        # Collision-aware reach's search (collision_search.py keeps its Python path too).
        Extension("rcmsnake.planning._collision", ["src/rcmsnake/planning/_collision.c"], optional=True),
    ],
    cmdclass={"build_ext": _BuildExt},
)
