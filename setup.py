"""Builds the optional compiled parts: the control step (rcmsnake/control/kernel.py compiled
by Cython, with DAQP's C code linked in), the sweep planner's inner loops
(rcmsnake.planning._sweep, plain C) and collision-aware reach's search
(rcmsnake.planning._collision, plain C).

Everything else is configured in pyproject.toml. ``kernel.py`` is Python and Cython source
at once (Cython's pure-Python mode): where Cython or a C compiler is missing, the package
installs without the extension and the same file runs as Python, with the same results,
slower (``rcmsnake.control.compiled.available()`` tells which).

DAQP: the compiled step calls DAQP's C API (``control/daqp_c.h``) on C sources of the daqp
release this build sees (the build environment's daqp, a build requirement), which are not
kept in this repository: ``RCMSNAKE_DAQP_SRC`` names an unpacked daqp sdist (or its
``.tar.gz``) for an offline build, ``RCMSNAKE_DAQP_SRC=none`` builds without; otherwise pip
downloads that release's sdist from the configured package index. Without DAQP's sources
the kernel is still built and its step calls daqp's Python binding
(``rcmsnake.control.compiled.daqp_mode()`` tells which).
"""

import glob
import os
import subprocess
import sys
import tarfile
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

# The flags daqp's own extension is built with (its setup.py): the copy compiled here is
# the program daqp's wheel runs, up to the compiler's rounding (tests/test_daqp_c.py).
_DAQP_FLAGS = ["-O3", "-fassociative-math", "-fno-signed-zeros", "-fno-trapping-math"]


def _daqp_version():
    try:
        from importlib.metadata import PackageNotFoundError, version
        return version("daqp")
    except PackageNotFoundError:
        return None


def _daqp_tree(root):
    """The folder of an unpacked daqp sdist under ``root`` holding csrc/include/api.h."""
    for top in [root] + sorted(glob.glob(os.path.join(root, "*"))):
        if os.path.isfile(os.path.join(top, "csrc", "include", "api.h")):
            return top
    return None


def _sdist_version(tree):
    with open(os.path.join(tree, "PKG-INFO"), encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("Version:"):
                return line.split(":", 1)[1].strip()
    return None


def _unpack(archive, into):
    with tarfile.open(archive) as tar:
        if hasattr(tarfile, "data_filter"):  # Python >= 3.11.4: no links or paths out of `into`
            tar.extractall(into, filter="data")
        else:
            tar.extractall(into)
    return _daqp_tree(into)


def _daqp_sources(work):
    """(sdist folder, version) of DAQP's C sources for this build, or (None, why not)."""
    wanted = _daqp_version()
    given = os.environ.get("RCMSNAKE_DAQP_SRC", "").strip()
    if given.lower() == "none":
        return None, "RCMSNAKE_DAQP_SRC=none"
    if given:
        tree = _unpack(given, work) if os.path.isfile(given) else _daqp_tree(given)
        if tree is None:
            return None, f"RCMSNAKE_DAQP_SRC={given}: no daqp sdist (csrc/include/api.h)"
    else:
        if wanted is None:
            return None, "daqp is not installed in the build environment"
        cmd = [sys.executable, "-m", "pip", "download", f"daqp=={wanted}", "--no-binary", ":all:",
               "--no-deps", "--no-build-isolation", "--retries", "1", "--quiet", "-d", work]
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as err:
            return None, f"pip download daqp=={wanted}: {err}"
        archives = glob.glob(os.path.join(work, "daqp-*.tar.gz"))
        if run.returncode or not archives:
            tail = (run.stderr.strip().splitlines() or ["no sdist"])[-1]
            return None, f"pip download daqp=={wanted} failed: {tail}"
        tree = _unpack(archives[0], work)
        if tree is None:
            return None, f"the daqp {wanted} sdist holds no csrc/include/api.h"
    version = _sdist_version(tree) if os.path.isfile(os.path.join(tree, "PKG-INFO")) else None
    if version is None:
        return None, f"{tree}: no PKG-INFO version"
    if wanted is not None and version != wanted:
        return None, f"the daqp sources are {version}, the build environment's daqp is {wanted}"
    return tree, version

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

    def build_extension(self, ext):
        if ext.name == "rcmsnake.control.kernel":
            self._add_daqp(ext)
        super().build_extension(ext)

    def _add_daqp(self, ext):
        """Compiles DAQP's C sources (with daqp's own flags) into the kernel extension."""
        os.makedirs(self.build_temp, exist_ok=True)
        work = tempfile.mkdtemp(prefix="daqp-", dir=os.path.abspath(self.build_temp))
        tree, version = _daqp_sources(work)
        if tree is None:
            print(f"rcmsnake: the compiled step calls daqp's Python binding ({version})")
            return
        csrc = os.path.join(tree, "csrc")
        sources = sorted(glob.glob(os.path.join(csrc, "src", "*.c")))
        flags = ["/O2"] if self.compiler.compiler_type == "msvc" else _DAQP_FLAGS
        try:
            objects = self.compiler.compile(sources, output_dir=work,
                                            include_dirs=[os.path.join(csrc, "include")],
                                            extra_postargs=flags)
        except Exception as err:  # a compiler that refuses DAQP: the Python binding
            print(f"rcmsnake: DAQP {version} did not compile ({err}); the compiled step calls "
                  "daqp's Python binding")
            return
        ext.extra_objects = list(ext.extra_objects or []) + objects
        ext.include_dirs = list(ext.include_dirs) + [os.path.join(csrc, "include")]
        ext.define_macros = list(ext.define_macros) + [("RCMSNAKE_DAQP_VERSION", f'"{version}"')]
        print(f"rcmsnake: the compiled step calls DAQP {version}'s C API ({len(sources)} C files)")


ext_modules = []
if cythonize is not None:
    ext_modules = cythonize(
        [Extension(name, [path], include_dirs=[numpy.get_include(), *extra], optional=True,
                   depends=extra and ["src/rcmsnake/control/daqp_c.h"],
                   define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])
         for name, path, extra in (
             # the step (daqp_c.h: its DAQP call; _BuildExt adds DAQP's C code)
             ("rcmsnake.control.kernel", "src/rcmsnake/control/kernel.py", ["src/rcmsnake/control"]),
             # the free-space fixture's arithmetic (its own Python fallback too)
             ("rcmsnake.control.fixtures.freespace", "src/rcmsnake/control/fixtures/freespace.py", []))],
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
