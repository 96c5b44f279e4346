"""Builds the optional compiled parts: the control step (rcmsnake/control/kernel.py compiled
by Cython), the sweep planner's inner loops (rcmsnake.planning._sweep, plain C) and
collision-aware reach's search (rcmsnake.planning._collision, plain C).

Everything else is configured in pyproject.toml. ``kernel.py`` is Python and Cython source
at once (Cython's pure-Python mode): where Cython or a C compiler is missing, the package
installs without the extension and the same file runs as Python, with the same results,
slower (``rcmsnake.control.compiled.available()`` tells which).
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

try:
    import numpy
    from Cython.Build import cythonize
except ImportError:  # no Cython: the kernel runs as Python
    cythonize = None


class _BuildExt(build_ext):
    """Adds the flags that keep the C compiler to the source's arithmetic order."""

    def build_extensions(self):
        if self.compiler.compiler_type == "msvc":
            flags = ["/O2", "/fp:precise"]
        else:
            # No fused multiply-adds and no fast math: each product and sum is rounded as
            # Python rounds it, so the compiled kernel gives the Python file's bits.
            flags = ["-O2", "-ffp-contract=off", "-fno-fast-math"]
        for ext in self.extensions:
            ext.extra_compile_args = flags + list(ext.extra_compile_args or [])
        super().build_extensions()


ext_modules = []
if cythonize is not None:
    ext_modules = cythonize(
        [Extension(name, [path], include_dirs=[numpy.get_include()], optional=True,
                   define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])
         for name, path in (("rcmsnake.control.kernel", "src/rcmsnake/control/kernel.py"),
                            # the free-space fixture's arithmetic (its own Python fallback too)
                            ("rcmsnake.control.fixtures.freespace",
                             "src/rcmsnake/control/fixtures/freespace.py"))],
        compiler_directives={"language_level": 3, "cpow": True, "wraparound": False,
                             "cdivision": False, "embedsignature": True},
        quiet=True,
    )
    for ext in ext_modules:
        ext.optional = True  # a failed compile leaves the Python file in charge

# The sweep planner's inner loops (each has its Python path too; no Cython needed).
ext_modules.append(
    Extension("rcmsnake.planning._sweep", ["src/rcmsnake/planning/_sweep.c"], optional=True)
)
# Collision-aware reach's search (collision_search.py keeps its Python path too).
ext_modules.append(
    Extension("rcmsnake.planning._collision", ["src/rcmsnake/planning/_collision.c"], optional=True)
)

setup(ext_modules=ext_modules, cmdclass={"build_ext": _BuildExt})
