# mypy: ignore-errors
# (Cython pure-Python mode: the annotations here are C types -- cython.double, typed
# memoryviews -- that Cython checks when it compiles this file; mypy does not read them.)
"""The control step's arithmetic, written once: kinematics, fixture rows and margins, the
objective, and the common case of a step.

This file is Python and Cython source at once (Cython's pure-Python mode): the types in its
annotations are C types when it is compiled (``setup.py`` compiles it where Cython and a C
compiler are there) and plain Python when it is not (an install without either imports this
file as it is, slower). Every caller -- :class:`RobotState` on the Python path, the built-in
fixtures' :meth:`~rcmsnake.control.fixtures.Fixture.constraint` and ``margin``, the
controller's objective, and the compiled step :class:`Step` -- runs these same functions,
so both paths agree bit for bit by construction (IEEE double arithmetic in the order
written; ``setup.py`` turns off fused multiply-adds so the C compiler keeps that order).

A fixture's kernel is a :class:`FixtureKernel`: ``constrain`` writes its rows (or its box)
into the step's buffers, ``margin`` measures its exact margin. A fixture written in Python
only (``constraint``/``margin`` methods) is wrapped by :class:`PythonFixture` and runs in
the same step through Python calls; one whose arithmetic is compiled in a module of its
own (the free-space fixture's) by :class:`BufferFixture`, through that module's
buffers. See the README, "How to add a fixture".
"""

from __future__ import annotations

import math
import time

try:
    import cython
except ImportError:  # no Cython: this file runs as plain Python
    from . import _cython_shim as cython  # type: ignore[no-redef]

import numpy as np

if cython.compiled:  # libm's functions, called from C (Python's math module calls the same)
    from cython.cimports import numpy as cnp
    from cython.cimports.libc.math import acos, cos, fabs, isfinite, sin, sqrt
    from cython.cimports.libc.string import memcpy
    from cython.cimports.cpython.conversion import PyOS_double_to_string
    from cython.cimports.cpython.mem import PyMem_Free, PyMem_Malloc, PyMem_Realloc
    from cython.cimports.cpython.time import perf_counter as _perf_counter  # time.perf_counter's clock
    from cython.cimports.cpython.unicode import PyUnicode_AsUTF8AndSize, PyUnicode_DecodeUTF8
    # DAQP's C API behind one call (daqp_c.h; a stub where setup.py had no DAQP sources)
    from cython.cimports.rcmsnake.control.daqp_c import rcm_daqp_solve, rcm_daqp_version

    cnp.import_array()
else:
    from math import acos, cos, fabs, sin, sqrt
    from math import isfinite as isfinite
    from time import perf_counter as _perf_counter

COMPILED = cython.compiled  # True in the extension built from this file


def daqp_c_version() -> str:
    """The daqp release whose C sources setup.py compiled into this extension (the step
    calls DAQP's C API directly), or "" (not compiled, or built without DAQP's sources: the
    step calls daqp.solve)."""
    if cython.compiled:
        return rcm_daqp_version.decode("ascii")
    return ""

INF = math.inf
ROWS_OVERFLOW = -3  # constrain(): more rows than the buffer holds
BOX = -1  # constrain(): a position (recoverable) box was written
SPEED_BOX = -2  # constrain(): a speed box was written
# The same as C constants for the kernels (module globals are Python objects, looked up
# and converted at each use).
_INF = cython.declare(cython.double, math.inf)
_ROWS_OVERFLOW = cython.declare(cython.int, -3)
_BOX = cython.declare(cython.int, -1)
_SPEED_BOX = cython.declare(cython.int, -2)


# ------------------------------------------------------------------------------ robot
@cython.cclass
class RobotParams:
    """A coupled robot's parameters as the kinematics reads them (made by CoupledRobot)."""

    d: cython.double[6]
    a: cython.double[6]
    ca: cython.double[6]
    sa: cython.double[6]
    w: cython.double[64]
    dw: cython.double[64]
    sines: cython.double[12]
    tool: cython.double
    cr: cython.double
    sr: cython.double
    lo: cython.double
    hi: cython.double
    inv_length: cython.double
    n_minus_1: cython.double
    arc_length: cython.double
    tendon_offset: cython.double
    two: cython.double
    kind: cython.int
    nh: cython.int
    sdm: object
    args: tuple

    def __init__(self, d, a, ca, sa, tool: float, cr: float, sr: float, lo: float, hi: float,
                 kind: int, params: tuple, sdm: object) -> None:
        """``kind`` 0: Bernstein SDM model (params: inv_length, n - 1, w, dw, sines);
        1: constant curvature (params: arc length, tendon offset); 2: any other SDM,
        evaluated through its ``tip_and_derivative``."""
        self.args = (tuple(d), tuple(a), tuple(ca), tuple(sa), tool, cr, sr, lo, hi, kind, params, sdm)
        self.d = list(d)
        self.a = list(a)
        self.ca = list(ca)
        self.sa = list(sa)
        self.tool = tool
        self.cr = cr
        self.sr = sr
        self.lo = lo
        self.hi = hi
        self.kind = kind
        self.sdm = sdm
        self.two = 2.0
        self.w = [0.0] * 64
        self.dw = [0.0] * 64
        self.sines = [0.0] * 12
        self.nh = 0
        self.inv_length = self.n_minus_1 = self.arc_length = self.tendon_offset = 0.0
        if kind == 0:
            inv_length, n_minus_1, w, dw, sines = params
            if len(w) > 64:
                raise ValueError("an SDM model of Bernstein degree above 63")
            self.inv_length = inv_length
            self.n_minus_1 = n_minus_1
            self.nh = len(w)
            self.w = list(w) + [0.0] * (64 - len(w))
            self.dw = list(dw) + [0.0] * (64 - len(dw))
            self.sines = list(sines)
        elif kind == 1:
            self.arc_length, self.tendon_offset = params

    def __reduce__(self):
        return (RobotParams, self.args)

    def sdm_eval(self, c: cython.double) -> tuple:
        """(x, z, dx/dc, dz/dc) of the SDM at an already-checked cable ``c`` [m]."""
        out: cython.double[4] = [0.0, 0.0, 0.0, 0.0]
        self._sdm(c, out)
        return out[0], out[1], out[2], out[3]

    @cython.cfunc
    def _sdm(self, c: cython.double, out: cython.double[4]) -> cython.int:
        k: cython.int
        if self.kind == 0:
            t: cython.double = c * self.inv_length
            l: cython.double = 1.0 - t
            s: cython.double = t / l
            acc: cython.double = 0.0
            dacc: cython.double = 0.0
            for k in range(self.nh):
                acc = acc * s + self.w[k]
                dacc = dacc * s + self.dw[k]
            ln1: cython.double = l ** self.n_minus_1
            x: cython.double = acc * ln1 * l
            dx: cython.double = dacc * ln1
            p1: cython.double = self.sines[1] * x + self.sines[2]
            p2: cython.double = self.sines[5] * x + self.sines[6]
            p3: cython.double = self.sines[9] * x + self.sines[10]
            out[0] = x
            out[1] = (self.sines[0] * sin(p1) + self.sines[4] * sin(p2)
                      + self.sines[8] * sin(p3))
            out[2] = dx
            out[3] = (self.sines[3] * cos(p1) + self.sines[7] * cos(p2)
                      + self.sines[11] * cos(p3)) * dx
        elif self.kind == 1:
            big_l: cython.double = self.arc_length
            kk: cython.double = 1.0 / self.tendon_offset
            th: cython.double = c * kk
            xv: cython.double
            zv: cython.double
            dx_dth: cython.double
            dz_dth: cython.double
            if abs(th) < 1e-2:
                t2: cython.double = th * th
                xv = big_l * th * (0.5 - t2 * (1.0 / 24.0 - t2 / 720.0))
                zv = big_l * (1.0 - t2 * (1.0 / 6.0 - t2 * (1.0 / 120.0 - t2 / 5040.0)))
                dx_dth = big_l * (0.5 - t2 * (1.0 / 8.0 - t2 / 144.0))
                dz_dth = big_l * th * (-1.0 / 3.0 + t2 * (1.0 / 30.0 - t2 / 840.0))
            else:
                sn: cython.double = sin(th)
                co: cython.double = cos(th)
                versine: cython.double = 2.0 * sin(0.5 * th) ** self.two  # libm's pow
                xv = big_l * versine / th
                zv = big_l * sn / th
                dx_dth = big_l * (th * sn - versine) / (th * th)
                dz_dth = big_l * (th * co - sn) / (th * th)
            out[0] = xv
            out[1] = zv
            out[2] = dx_dth * kk
            out[3] = dz_dth * kk
        else:
            tip, dtip = self.sdm.tip_and_derivative(c)
            out[0] = float(tip[0])
            out[1] = float(tip[2])
            out[2] = float(dtip[0])
            out[3] = float(dtip[2])
        return 0

    @cython.cfunc
    def _fill(self, st: RobotState) -> cython.int:
        """The kinematics of ``st.qv`` (already set and checked) into ``st``."""
        cable: cython.double = st.qv[6]
        c: cython.double = cable
        if c < self.lo:
            c = self.lo
        if c > self.hi:
            c = self.hi
        loc: cython.double[4] = [0.0, 0.0, 0.0, 0.0]
        self._sdm(c, loc)
        tx: cython.double = loc[0]
        tz: cython.double = loc[1]
        dx: cython.double = loc[2]
        dz: cython.double = loc[3]
        # the D-H chain (DHArm.chain): frame i's z axis and origin are joint i+1's
        zs: cython.double[18] = [0.0] * 18
        ps: cython.double[18] = [0.0] * 18
        r: cython.double[9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        px: cython.double = 0.0
        py: cython.double = 0.0
        pz: cython.double = 0.0
        i: cython.int
        for i in range(6):
            zs[3 * i] = r[2]
            zs[3 * i + 1] = r[5]
            zs[3 * i + 2] = r[8]
            ps[3 * i] = px
            ps[3 * i + 1] = py
            ps[3 * i + 2] = pz
            th: cython.double = st.qv[i]
            ct: cython.double = cos(th)
            sn: cython.double = sin(th)
            di: cython.double = self.d[i]
            ai: cython.double = self.a[i]
            ca: cython.double = self.ca[i]
            sa: cython.double = self.sa[i]
            x0: cython.double = r[0] * ct + r[1] * sn
            x1: cython.double = r[3] * ct + r[4] * sn
            x2: cython.double = r[6] * ct + r[7] * sn
            y0: cython.double = r[1] * ct - r[0] * sn
            y1: cython.double = r[4] * ct - r[3] * sn
            y2: cython.double = r[7] * ct - r[6] * sn
            ny0: cython.double = y0 * ca + r[2] * sa
            ny1: cython.double = y1 * ca + r[5] * sa
            ny2: cython.double = y2 * ca + r[8] * sa
            nz0: cython.double = r[2] * ca - y0 * sa
            nz1: cython.double = r[5] * ca - y1 * sa
            nz2: cython.double = r[8] * ca - y2 * sa
            px += r[2] * di + x0 * ai
            py += r[5] * di + x1 * ai
            pz += r[8] * di + x2 * ai
            r[0] = x0
            r[1] = ny0
            r[2] = nz0
            r[3] = x1
            r[4] = ny1
            r[5] = nz1
            r[6] = x2
            r[7] = ny2
            r[8] = nz2
        cr: cython.double = self.cr
        sr: cython.double = self.sr
        length: cython.double = self.tool
        fx: cython.double = cr * tx
        fy: cython.double = sr * tx
        fz: cython.double = length + tz
        ex: cython.double = px + (r[0] * fx + r[1] * fy + r[2] * fz)
        ey: cython.double = py + (r[3] * fx + r[4] * fy + r[5] * fz)
        ez: cython.double = pz + (r[6] * fx + r[7] * fy + r[8] * fz)
        gx: cython.double = cr * dx
        gy: cython.double = sr * dx
        gz: cython.double = dz
        for i in range(6):
            zx: cython.double = zs[3 * i]
            zy: cython.double = zs[3 * i + 1]
            zz: cython.double = zs[3 * i + 2]
            ax: cython.double = px - ps[3 * i]
            ay: cython.double = py - ps[3 * i + 1]
            az: cython.double = pz - ps[3 * i + 2]
            bx: cython.double = ex - ps[3 * i]
            by: cython.double = ey - ps[3 * i + 1]
            bz: cython.double = ez - ps[3 * i + 2]
            st.cols[6 * i] = zy * az - zz * ay
            st.cols[6 * i + 1] = zz * ax - zx * az
            st.cols[6 * i + 2] = zx * ay - zy * ax
            st.cols[6 * i + 3] = zx
            st.cols[6 * i + 4] = zy
            st.cols[6 * i + 5] = zz
            st.tj[i] = zy * bz - zz * by
            st.tj[7 + i] = zz * bx - zx * bz
            st.tj[14 + i] = zx * by - zy * bx
        st.tj[6] = r[0] * gx + r[1] * gy + r[2] * gz
        st.tj[13] = r[3] * gx + r[4] * gy + r[5] * gz
        st.tj[20] = r[6] * gx + r[7] * gy + r[8] * gz
        for i in range(9):
            st.rot[i] = r[i]
        st.fp[0] = px
        st.fp[1] = py
        st.fp[2] = pz
        st.tipv[0] = ex
        st.tipv[1] = ey
        st.tipv[2] = ez
        st.sb[0] = px + length * r[2]
        st.sb[1] = py + length * r[5]
        st.sb[2] = pz + length * r[8]
        ax2: cython.double = r[2]
        ay2: cython.double = r[5]
        az2: cython.double = r[8]
        for i in range(6):
            zx = st.cols[6 * i + 3]
            zy = st.cols[6 * i + 4]
            zz = st.cols[6 * i + 5]
            st.rates[3 * i] = zy * az2 - zz * ay2
            st.rates[3 * i + 1] = zz * ax2 - zx * az2
            st.rates[3 * i + 2] = zx * ay2 - zy * ax2
        st.closest_ok = 0
        st.arrays = None
        st.mfix = None
        st.margins = None
        return 0

    def state_of(self, q, slack: cython.double) -> object:
        """The state at ``q`` when ``q`` is a float64 array of shape (7,), finite, its
        cable within the SDM's range widened by ``slack`` [m] (``CoupledRobot.check_q``'s
        test); else None: ``CoupledRobot.state`` checks it and names the problem."""
        qs: cython.double[7] = [0.0] * 7
        i: cython.int
        if _read(q, 7, qs) != 0:
            return None
        for i in range(7):
            if not isfinite(qs[i]):
                return None
        if not (self.lo - slack <= qs[6] <= self.hi + slack):
            return None
        st: RobotState = _new_state(RobotState)
        for i in range(7):
            st.qv[i] = qs[i]
        self._fill(st)
        return st

    def state(self, q, state_type=None) -> RobotState:
        """The state at ``q`` (a checked 7-vector of floats), of ``state_type``."""
        st: RobotState = _new_state(RobotState if state_type is None else state_type)
        i: cython.int
        for i in range(7):
            st.qv[i] = float(q[i])
        self._fill(st)
        return st


@cython.cfunc
def _new_state(kind: object) -> RobotState:
    st = kind.__new__(kind)
    if not cython.compiled:
        _lists(st)
    return st


def _lists(st) -> None:
    """Plain Python: a state's C arrays as lists of its own."""
    for name, n in (("qv", 7), ("rot", 9), ("fp", 3), ("tipv", 3), ("sb", 3), ("tj", 21),
                    ("cols", 36), ("rates", 18), ("cpt", 3), ("ckey", 3), ("cjac", 21)):
        setattr(st, name, [0.0] * n)
    st.closest_ok = 0
    st.cs = 0.0
    st.arrays = None
    st.mfix = None
    st.margins = None
    st.wn = 0
    st.wkey = [0] * 7
    st.wbox = [0] * 7


@cython.cfunc
def _vec(src: cython.p_double, n: cython.int) -> object:
    """A new float64 array of the n doubles at src."""
    if cython.compiled:
        dims: cnp.npy_intp[1] = [n]
        arr = cnp.PyArray_SimpleNew(1, dims, cnp.NPY_DOUBLE)
        memcpy(cnp.PyArray_DATA(arr), src, n * cython.sizeof(cython.double))
        return arr
    else:
        return np.array([float(src[i]) for i in range(n)])


@cython.cfunc
def _read(obj: object, n: cython.int, out: cython.p_double) -> cython.int:
    """Copy a native, aligned float64 array of shape (n,) into out: 0, else -1."""
    if cython.compiled:
        if not cnp.PyArray_CheckExact(obj):
            return -1
        a: cnp.ndarray = obj
        if (cnp.PyArray_NDIM(a) != 1 or cnp.PyArray_DIM(a, 0) != n
                or cnp.PyArray_TYPE(a) != cnp.NPY_DOUBLE or not cnp.PyArray_ISNOTSWAPPED(a)
                or not cnp.PyArray_ISALIGNED(a)):
            return -1
        data: cython.p_char = cython.cast(cython.p_char, cnp.PyArray_DATA(a))
        stride: cnp.npy_intp = cnp.PyArray_STRIDE(a, 0)
        i: cython.int
        for i in range(n):
            out[i] = cython.cast(cython.p_double, data + i * stride)[0]
        return 0
    else:
        if (type(obj) is not np.ndarray or obj.shape != (n,) or obj.dtype != np.float64
                or not obj.dtype.isnative):
            return -1
        for i in range(n):
            out[i] = float(obj[i])
        return 0


@cython.cfunc
def _frozen_buf(buf: cython.p_double, rows: cython.int, cols: cython.int) -> object:
    """A new read-only float64 array of the rows x cols doubles at buf (rows 1: a vector)."""
    if cython.compiled:
        dims: cnp.npy_intp[2] = [rows, cols]
        arr = (cnp.PyArray_SimpleNew(1, cython.address(dims[1]), cnp.NPY_DOUBLE) if rows == 1
               else cnp.PyArray_SimpleNew(2, dims, cnp.NPY_DOUBLE))
        memcpy(cnp.PyArray_DATA(arr), buf, rows * cols * cython.sizeof(cython.double))
        cnp.PyArray_CLEARFLAGS(arr, cnp.NPY_ARRAY_WRITEABLE)
        return arr
    else:
        return _frozen([float(buf[i]) for i in range(rows * cols)], (cols,) if rows == 1 else (rows, cols))


def _frozen(values, shape) -> np.ndarray:
    out = np.array(values, dtype=float).reshape(shape)
    out.setflags(write=False)
    return out


@cython.cclass
class RobotState:
    """Kinematic quantities of one configuration, computed once and shared by all users.

    Attributes (world frame, SI units; read-only arrays, built on first access):
        q: The 7-vector configuration.
        flange: Flange pose (4, 4).
        arm_jacobian: Arm geometric Jacobian at the flange (6, 6), rows [linear; angular].
        axis_point: Flange origin, a point of the shaft axis [m].
        axis: Unit direction of the shaft axis (flange z), pointing towards the snake.
        snake_base: Snake base position [m].
        tip: SDM tip position [m].
        tip_jacobian: Linear tip Jacobian (3, 7).

    Made by :meth:`CoupledRobot.state` (or ``RobotState(robot, q)`` with a checked q).
    """

    qv: cython.double[7]
    rot: cython.double[9]
    fp: cython.double[3]
    tipv: cython.double[3]
    sb: cython.double[3]
    tj: cython.double[21]
    cols: cython.double[36]
    rates: cython.double[18]
    cpt: cython.double[3]
    ckey: cython.double[3]
    cjac: cython.double[21]
    cs: cython.double
    closest_ok: cython.int
    arrays: dict
    mfix: object
    margins: object
    wn: cython.int  # the working set of the step that made this state (working_set)
    wkey: cython.longlong[7]
    wbox: cython.int[7]

    def __init__(self, robot, q) -> None:
        if not cython.compiled:
            _lists(self)
        i: cython.int
        for i in range(7):
            self.qv[i] = float(q[i])
        params: RobotParams = robot._params
        params._fill(self)

    # -- arrays, built on first access ---------------------------------------------------
    @cython.cfunc
    def _array(self, name: str) -> object:
        if self.arrays is None:
            self.arrays = {}
        out = self.arrays.get(name)
        if out is not None:
            return out
        buf: cython.double[36] = [0.0] * 36
        rows: cython.int = 1
        cols: cython.int = 3
        i: cython.int
        r: cython.int
        j: cython.int
        if name == "q":
            cols = 7
            for i in range(7):
                buf[i] = self.qv[i]
        elif name == "tip":
            for i in range(3):
                buf[i] = self.tipv[i]
        elif name == "axis":
            buf[0] = self.rot[2]
            buf[1] = self.rot[5]
            buf[2] = self.rot[8]
        elif name == "axis_point":
            for i in range(3):
                buf[i] = self.fp[i]
        elif name == "snake_base":
            for i in range(3):
                buf[i] = self.sb[i]
        elif name == "tip_jacobian":
            rows, cols = 3, 7
            for i in range(21):
                buf[i] = self.tj[i]
        elif name == "arm_jacobian":
            rows, cols = 6, 6
            for r in range(6):
                for j in range(6):
                    buf[6 * r + j] = self.cols[6 * j + r]
        elif name == "axis_jacobian":
            rows, cols = 3, 7
            for r in range(3):
                for j in range(7):
                    buf[7 * r + j] = self.rates[3 * j + r] if j < 6 else 0.0
        else:
            raise KeyError(name)
        out = _frozen_buf(buf, rows, cols)
        self.arrays[name] = out
        return out

    @property
    def q(self) -> np.ndarray:
        return self._array("q")

    @q.setter
    def q(self, value) -> None:
        self._assign("q", value)

    @property
    def tip(self) -> np.ndarray:
        return self._array("tip")

    @tip.setter
    def tip(self, value) -> None:
        self._assign("tip", value)

    @property
    def axis(self) -> np.ndarray:
        return self._array("axis")

    @axis.setter
    def axis(self, value) -> None:
        self._assign("axis", value)

    @property
    def axis_point(self) -> np.ndarray:
        return self._array("axis_point")

    @axis_point.setter
    def axis_point(self, value) -> None:
        self._assign("axis_point", value)

    @property
    def snake_base(self) -> np.ndarray:
        return self._array("snake_base")

    @snake_base.setter
    def snake_base(self, value) -> None:
        self._assign("snake_base", value)

    @property
    def tip_jacobian(self) -> np.ndarray:
        return self._array("tip_jacobian")

    @tip_jacobian.setter
    def tip_jacobian(self, value) -> None:
        self._assign("tip_jacobian", value)

    @property
    def arm_jacobian(self) -> np.ndarray:
        return self._array("arm_jacobian")

    @arm_jacobian.setter
    def arm_jacobian(self, value) -> None:
        self._assign("arm_jacobian", value)

    @cython.cfunc
    def _assign(self, name: str, value) -> cython.int:
        """A quantity set by hand (e.g. a plant's true tip): the kernels read it too; the
        cached derived quantities and margins are dropped."""
        v = np.array(value, dtype=float).ravel()
        sizes = {"q": 7, "tip": 3, "axis": 3, "axis_point": 3, "snake_base": 3,
                 "tip_jacobian": 21, "arm_jacobian": 36}
        if v.shape[0] != sizes[name]:
            raise ValueError(f"RobotState.{name} needs {sizes[name]} values, got {v.shape[0]}")
        i: cython.int
        for i in range(v.shape[0]):
            x: cython.double = v[i]
            if name == "q":
                self.qv[i] = x
            elif name == "tip":
                self.tipv[i] = x
            elif name == "axis":
                self.rot[3 * i + 2] = x
            elif name == "axis_point":
                self.fp[i] = x
            elif name == "snake_base":
                self.sb[i] = x
            elif name == "tip_jacobian":
                self.tj[i] = x
            else:  # arm_jacobian, row-major (6, 6): row r, joint j
                self.cols[6 * (i % 6) + i // 6] = x
        self.arrays = None
        self.closest_ok = 0
        self.mfix = None
        self.margins = None
        _clear_working(self)
        return 0

    @property
    def flange(self) -> np.ndarray:
        """Flange pose (4, 4) in the world."""
        out = np.eye(4)
        out[:3, :3] = np.reshape([self.rot[i] for i in range(9)], (3, 3))
        out[:3, 3] = [self.fp[0], self.fp[1], self.fp[2]]
        return out

    def axis_jacobian(self) -> np.ndarray:
        """Jacobian (3, 7) of the shaft direction: d(axis) = omega x axis."""
        return self._array("axis_jacobian")

    def export(self, out: cython.double[::1]) -> None:
        """q (7), the flange rotation (9, row-major), the flange position (3), the snake base
        (3) and the arm Jacobian's columns (36) into ``out`` (58 doubles, bit for bit): the
        state in one call for a fixture's own compiled arithmetic (fixtures/freespace.py)."""
        _export(self, out)

    # -- margins of a step, kept for the next step's build --------------------------------
    def cache_margins(self, fixtures: tuple, margins: tuple) -> None:
        """Remember the exact margins of ``fixtures`` (a tuple) at this state."""
        self.mfix = fixtures
        self.margins = margins

    @property
    def working_set(self) -> tuple:
        """The QP's working set in the step that made this state, the next step's DAQP
        start (README, "Fast path", "Each step starts DAQP where the last one ended"):
        ``(row_keys, box)``, the keys of the active rows (see :func:`row_keys`) and per
        joint 0 (free), 1 (at its upper step bound) or 3 (at its lower one). Empty for a
        state made from a configuration; pickled and copied with the state."""
        return (tuple([int(self.wkey[i]) for i in range(self.wn)]),
                tuple([int(self.wbox[i]) for i in range(7)]))

    def cached_margins(self, fixtures: tuple):
        """The margins remembered for this very tuple of fixtures, else None."""
        if self.mfix is not None and self.mfix is fixtures:
            return self.margins
        return None

    # -- derived quantities (shared by the fixtures and tasks) ----------------------------
    def depth_jacobian(self, point) -> np.ndarray:
        """Gradient (7,) of ``axis . (flange origin - point)``: how the depth of the shaft
        past ``point`` (fixed in the world) changes with q."""
        out = np.zeros(7)
        p: cython.double[3] = [float(point[0]), float(point[1]), float(point[2])]
        g: cython.double[7] = [0.0] * 7
        self._depth_grad(p, g)
        for i in range(6):
            out[i] = g[i]
        return out

    @cython.cfunc
    def _depth_grad(self, p: cython.double[3], g: cython.double[7]) -> cython.int:
        ax: cython.double = self.rot[2]
        ay: cython.double = self.rot[5]
        az: cython.double = self.rot[8]
        wx: cython.double = self.fp[0] - p[0]
        wy: cython.double = self.fp[1] - p[1]
        wz: cython.double = self.fp[2] - p[2]
        i: cython.int
        for i in range(6):
            g[i] = (ax * self.cols[6 * i] + ay * self.cols[6 * i + 1] + az * self.cols[6 * i + 2]
                    + wx * self.rates[3 * i] + wy * self.rates[3 * i + 1]
                    + wz * self.rates[3 * i + 2])
        g[6] = 0.0
        return 0

    @cython.cfunc
    def _closest(self, p: cython.double[3]) -> cython.int:
        """Closest point of the shaft axis to ``p`` (cpt), its arc length (cs), its (3, 7)
        Jacobian (cjac); cached for the last ``p``."""
        if (self.closest_ok and self.ckey[0] == p[0] and self.ckey[1] == p[1]
                and self.ckey[2] == p[2]):
            return 0
        ax: cython.double = self.rot[2]
        ay: cython.double = self.rot[5]
        az: cython.double = self.rot[8]
        fx: cython.double = self.fp[0]
        fy: cython.double = self.fp[1]
        fz: cython.double = self.fp[2]
        wx: cython.double = fx - p[0]
        wy: cython.double = fy - p[1]
        wz: cython.double = fz - p[2]
        s: cython.double = -(ax * wx + ay * wy + az * wz)
        self.cpt[0] = fx + s * ax
        self.cpt[1] = fy + s * ay
        self.cpt[2] = fz + s * az
        self.cs = s
        i: cython.int
        for i in range(6):
            vx: cython.double = self.cols[6 * i]
            vy: cython.double = self.cols[6 * i + 1]
            vz: cython.double = self.cols[6 * i + 2]
            dx: cython.double = self.rates[3 * i]
            dy: cython.double = self.rates[3 * i + 1]
            dz: cython.double = self.rates[3 * i + 2]
            t: cython.double = ax * vx + ay * vy + az * vz + wx * dx + wy * dy + wz * dz
            self.cjac[i] = vx + s * dx - ax * t
            self.cjac[7 + i] = vy + s * dy - ay * t
            self.cjac[14 + i] = vz + s * dz - az * t
        self.cjac[6] = 0.0
        self.cjac[13] = 0.0
        self.cjac[20] = 0.0
        self.ckey[0] = p[0]
        self.ckey[1] = p[1]
        self.ckey[2] = p[2]
        self.closest_ok = 1
        return 0

    def closest_point(self, point) -> tuple:
        """Closest point of the shaft axis to ``point``, its arc length from the flange, and
        the (3, 7) Jacobian of that closest point (``point`` fixed in the world)."""
        p: cython.double[3] = [float(point[0]), float(point[1]), float(point[2])]
        self._closest(p)
        return (np.array([self.cpt[i] for i in range(3)]), self.cs,
                np.array([self.cjac[i] for i in range(21)]).reshape(3, 7))

    @cython.cfunc
    def _point_jac(self, o: cython.double[3], out: cython.double[21]) -> cython.int:
        """Linear Jacobian (3, 7) of a point at offset ``o`` from the flange origin:
        v_i - o x z_i per arm joint; the cable column is zero."""
        i: cython.int
        for i in range(6):
            zx: cython.double = self.cols[6 * i + 3]
            zy: cython.double = self.cols[6 * i + 4]
            zz: cython.double = self.cols[6 * i + 5]
            out[i] = self.cols[6 * i] - (o[1] * zz - o[2] * zy)
            out[7 + i] = self.cols[6 * i + 1] - (o[2] * zx - o[0] * zz)
            out[14 + i] = self.cols[6 * i + 2] - (o[0] * zy - o[1] * zx)
        out[6] = 0.0
        out[13] = 0.0
        out[20] = 0.0
        return 0

    def point_jacobian(self, offset) -> np.ndarray:
        """Linear Jacobian (3, 7) of a point rigidly attached to the flange; ``offset`` is
        the point minus the flange origin, in world coordinates [m]. The cable column is 0."""
        o: cython.double[3] = [float(offset[0]), float(offset[1]), float(offset[2])]
        out: cython.double[21] = [0.0] * 21
        self._point_jac(o, out)
        return np.array([out[i] for i in range(21)]).reshape(3, 7)

    def __reduce__(self):
        # Pickled (and copied) as its quantities, bit for bit, and its working set.
        return (_restore_state, (type(self), [self.qv[i] for i in range(7)],
                                 [self.rot[i] for i in range(9)], [self.fp[i] for i in range(3)],
                                 [self.tipv[i] for i in range(3)], [self.sb[i] for i in range(3)],
                                 [self.tj[i] for i in range(21)], [self.cols[i] for i in range(36)],
                                 [self.rates[i] for i in range(18)], self.working_set))


def _restore_state(kind, qv, rot, fp, tipv, sb, tj, cols, rates, working=((), (0,) * 7)) -> RobotState:
    st: RobotState = _new_state(kind)
    i: cython.int
    for i in range(7):
        st.qv[i] = qv[i]
    for i in range(9):
        st.rot[i] = rot[i]
    for i in range(3):
        st.fp[i] = fp[i]
        st.tipv[i] = tipv[i]
        st.sb[i] = sb[i]
    for i in range(21):
        st.tj[i] = tj[i]
    for i in range(36):
        st.cols[i] = cols[i]
    for i in range(18):
        st.rates[i] = rates[i]
    st.closest_ok = 0
    keys, box = working
    st.wn = min(len(keys), 7)
    for i in range(st.wn):
        st.wkey[i] = keys[i]
    for i in range(7):
        st.wbox[i] = box[i]
    return st


@cython.cfunc
def _clear_working(st: RobotState) -> cython.int:
    """No working set: the next step from ``st`` starts DAQP cold."""
    i: cython.int
    st.wn = 0
    for i in range(7):
        st.wbox[i] = 0
    return 0


# ----------------------------------------------------------------------- geometry
@cython.ccall
def rcm_distance(st: RobotState, px: cython.double, py: cython.double, pz: cython.double
                 ) -> cython.double:
    """Exact distance [m] from (px, py, pz) to the shaft axis of ``st``."""
    ax: cython.double = st.rot[2]
    ay: cython.double = st.rot[5]
    az: cython.double = st.rot[8]
    wx: cython.double = st.fp[0] - px
    wy: cython.double = st.fp[1] - py
    wz: cython.double = st.fp[2] - pz
    t: cython.double = ax * wx + ay * wy + az * wz
    ux: cython.double = wx - t * ax
    uy: cython.double = wy - t * ay
    uz: cython.double = wz - t * az
    return sqrt(ux * ux + uy * uy + uz * uz)


@cython.ccall
def insertion_depth(st: RobotState, px: cython.double, py: cython.double, pz: cython.double
                    ) -> cython.double:
    """Depth [m] of the snake base past (px, py, pz) along the shaft (exact)."""
    return (st.rot[2] * (st.sb[0] - px) + st.rot[5] * (st.sb[1] - py)
            + st.rot[8] * (st.sb[2] - pz))


@cython.ccall
def axis_angle(st: RobotState, ux: cython.double, uy: cython.double, uz: cython.double
               ) -> cython.double:
    """Angle [rad] between the shaft axis and the unit vector (ux, uy, uz)."""
    d: cython.double = ux * st.rot[2] + uy * st.rot[5] + uz * st.rot[8]
    if d > 1.0:
        d = 1.0
    if d < -1.0:
        d = -1.0
    return acos(d)


@cython.ccall
def distance3(ax: cython.double, ay: cython.double, az: cython.double, bx: cython.double,
              by: cython.double, bz: cython.double) -> cython.double:
    """|a - b| [m]: the tip error of a step."""
    dx: cython.double = ax - bx
    dy: cython.double = ay - by
    dz: cython.double = az - bz
    return sqrt(dx * dx + dy * dy + dz * dz)


@cython.cfunc
def _read3(obj: object, out: cython.double[3]) -> cython.int:
    """Copy a 3-vector into out (a float64 array directly, anything else by float())."""
    if _read(obj, 3, out) != 0:
        out[0] = float(obj[0])
        out[1] = float(obj[1])
        out[2] = float(obj[2])
    return 0


def geometry(st: RobotState, target, point, hole_axis) -> tuple:
    """(|tip - target|, the shaft axis's distance from ``point``, the insertion depth past
    ``point``, the shaft's angle to ``hole_axis`` or NaN if it is None) [m, rad]: a tick's
    log quantities, by the kernels the fixtures use."""
    t: cython.double[3] = [0.0, 0.0, 0.0]
    p: cython.double[3] = [0.0, 0.0, 0.0]
    u: cython.double[3] = [0.0, 0.0, 0.0]
    _read3(target, t)
    _read3(point, p)
    angle: cython.double = math.nan
    if hole_axis is not None:
        _read3(hole_axis, u)
        angle = axis_angle(st, u[0], u[1], u[2])
    return (distance3(st.tipv[0], st.tipv[1], st.tipv[2], t[0], t[1], t[2]),
            rcm_distance(st, p[0], p[1], p[2]), insertion_depth(st, p[0], p[1], p[2]), angle)


@cython.cfunc
def _tip_motion(tip: cython.double[3], target: cython.double[3], max_step: cython.double,
                dx: cython.double[3]) -> cython.int:
    """dx = target - tip, shortened to ``max_step`` (<= 0: unbounded)."""
    i: cython.int
    for i in range(3):
        dx[i] = target[i] - tip[i]
    if max_step > 0.0:
        norm: cython.double = sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2])
        if norm > max_step:
            f: cython.double = max_step / norm
            for i in range(3):
                dx[i] = dx[i] * f
    return 0


def tip_motion(tip, target, max_step) -> np.ndarray:
    """The desired tip motion ``dx`` [m] of a step (:meth:`TipPositionTask.error`)."""
    a: cython.double[3] = [float(tip[0]), float(tip[1]), float(tip[2])]
    b: cython.double[3] = [float(target[0]), float(target[1]), float(target[2])]
    out: cython.double[3] = [0.0, 0.0, 0.0]
    _tip_motion(a, b, -1.0 if max_step is None else max_step, out)
    return np.array([out[0], out[1], out[2]])


@cython.cfunc
@cython.boundscheck(False)
def _export(st: RobotState, out: cython.double[::1]) -> cython.int:
    """RobotState.export: the state's 58 doubles into ``out`` (its doc)."""
    i: cython.int
    if out.shape[0] < 58:
        raise ValueError("a state's export takes 58 doubles")
    for i in range(7):
        out[i] = st.qv[i]
    for i in range(9):
        out[7 + i] = st.rot[i]
    for i in range(3):
        out[16 + i] = st.fp[i]
        out[19 + i] = st.sb[i]
    for i in range(36):
        out[22 + i] = st.cols[i]
    return 0


# ----------------------------------------------------------------------- fixtures
@cython.cclass
class FixtureKernel:
    """A fixture's kernel: its linearised block and its exact margin at a state.

    ``capacity`` is the most rows ``constrain`` writes (0 for a box). ``constrain(st, dt,
    G, h, r0, lb, ub)`` writes its rows into ``G[r0:]``, ``h[r0:]`` and returns how many,
    or writes a box into ``lb``, ``ub`` and returns ``BOX`` (a position box) or
    ``SPEED_BOX``; ``ROWS_OVERFLOW`` when its rows do not fit. ``margin(st)``: >= 0 inside.
    """

    capacity: cython.int
    args: tuple
    own_keys = cython.declare(cython.bint, visibility="readonly")  # keys other than the indices

    def __init__(self, capacity: int = 0) -> None:
        self.capacity = capacity
        self.args = (capacity,)
        self.own_keys = False

    def __reduce__(self):  # pickled (and copied) as its constructor's arguments
        return (type(self), self.args)

    @property
    def rows(self) -> int:
        return self.capacity

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        raise NotImplementedError

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        raise NotImplementedError

    @cython.ccall
    def row_keys(self, out: cython.longlong[::1], r0: cython.int, n: cython.int,
                 base: cython.longlong) -> cython.int:
        """``base`` plus the keys of the ``n`` rows its last ``constrain`` made, into
        ``out[r0:r0 + n]``: a row's key names its constraint from one step to the next, for
        the warm start (:func:`row_keys`). Here a row's index in the block."""
        i: cython.int
        for i in range(n):
            out[r0 + i] = base + i
        return 0

    def block(self, st: RobotState, dt: float) -> tuple:
        """(kind, G, h) or (kind, lb, ub) at ``st`` in new arrays (:func:`block`): its
        ``constrain`` into buffers of its ``capacity``."""
        n: cython.int = self.capacity
        G = np.zeros((n, 7))
        h = np.zeros(n)
        lb = np.full(7, -_INF)
        ub = np.full(7, _INF)
        kind: cython.int = self.constrain(st, dt, G, h, 0, lb, ub)
        if kind >= 0:
            return kind, G[:kind], h[:kind]
        return kind, lb, ub


@cython.cclass
class PythonFixture(FixtureKernel):
    """The kernel of a fixture written in Python: its ``constraint`` and ``margin``."""

    fixture: object
    ctx: object
    keys: object

    def __init__(self, fixture: object, ctx: object) -> None:
        self.args = (fixture, ctx)
        self.capacity = 0
        self.fixture = fixture
        self.ctx = ctx
        self.keys = None

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        block = self.fixture.constraint(st, self.ctx)
        i: cython.int
        j: cython.int
        self.keys = getattr(block, "keys", None)
        if hasattr(block, "G"):
            g = np.asarray(block.G, dtype=float)
            hv = np.asarray(block.h, dtype=float)
            n: cython.int = g.shape[0]
            if g.ndim != 2 or g.shape[1] != 7 or hv.shape != (n,):
                return _ROWS_OVERFLOW
            if r0 + n > G.shape[0]:
                return _ROWS_OVERFLOW
            gv: cython.const[cython.double][:, :] = g  # typed views: a C copy, no Python indexing
            hw: cython.const[cython.double][:] = hv
            for i in range(n):
                for j in range(7):
                    G[r0 + i, j] = gv[i, j]
                h[r0 + i] = hw[i]
            return n
        lo = np.asarray(block.lb, dtype=float)
        hi = np.asarray(block.ub, dtype=float)
        for j in range(7):
            lb[j] = lo[j]
            ub[j] = hi[j]
        return _BOX if block.recoverable else _SPEED_BOX

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        return float(self.fixture.margin(st))

    @cython.ccall
    def row_keys(self, out: cython.longlong[::1], r0: cython.int, n: cython.int,
                 base: cython.longlong) -> cython.int:
        """Its last block's ``keys`` (:class:`Constraint`), else the rows' indices."""
        i: cython.int
        if self.keys is None:
            return FixtureKernel.row_keys(self, out, r0, n, base)
        kv = np.asarray(self.keys, dtype=np.int64)
        for i in range(n):
            out[r0 + i] = base + int(kv[i])
        return 0


@cython.cclass
class BufferFixture(FixtureKernel):
    """The kernel of a fixture whose arithmetic is compiled in a module of its own (the
    free-space fixture's ``_ToolKernel``, fixtures/freespace.py): the state goes into its
    buffer ``S`` (:meth:`RobotState.export`'s 58 doubles, written here), its rows come
    back in its buffers ``Gb`` (``capacity`` x 7) and ``Hb``, their keys in ``Kb``.
    ``arith.rows_of_export(state)`` makes the rows of the state whose export is in ``S``
    and returns their number; ``arith.margin_of_export(state)`` returns its exact margin
    there: two Python calls of the compiled arithmetic (no ``Constraint`` made, no array
    copied or converted)."""

    arith = cython.declare(object, visibility="readonly")
    sbuf: cython.double[::1]
    gbuf: cython.double[:, ::1]
    hbuf: cython.double[::1]
    kbuf: cython.longlong[::1]
    rows_of: object
    margin_of: object

    def __init__(self, arith: object) -> None:
        self.arith = arith
        self.args = (arith,)
        self.sbuf = arith.S
        self.gbuf = arith.Gb
        self.hbuf = arith.Hb
        self.kbuf = arith.Kb
        self.own_keys = True
        self.capacity = self.gbuf.shape[0]
        self.rows_of = arith.rows_of_export
        self.margin_of = arith.margin_of_export

    @cython.ccall
    @cython.boundscheck(False)
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        _export(st, self.sbuf)
        n: cython.int = self._rows(st)
        i: cython.int
        j: cython.int
        if r0 + n > G.shape[0] or r0 + n > h.shape[0]:
            return _ROWS_OVERFLOW  # the step's buffers: larger ones from the next step
        for i in range(n):
            for j in range(7):
                G[r0 + i, j] = self.gbuf[i, j]
            h[r0 + i] = self.hbuf[i]
        return n

    @cython.cfunc
    def _rows(self, st: RobotState) -> cython.int:
        n: cython.int = self.rows_of(st)
        if n < 0 or n > self.gbuf.shape[0]:  # its own buffers hold every row it can make
            raise RuntimeError(f"{type(self.arith).__name__} made {n} rows for buffers of "
                               f"{self.gbuf.shape[0]}")
        return n

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        _export(st, self.sbuf)
        return self.margin_of(st)

    @cython.ccall
    @cython.boundscheck(False)
    def row_keys(self, out: cython.longlong[::1], r0: cython.int, n: cython.int,
                 base: cython.longlong) -> cython.int:
        """Its arithmetic's keys of the rows it last made (``Kb``)."""
        i: cython.int
        for i in range(n):
            out[r0 + i] = base + self.kbuf[i]
        return 0

    def block(self, st: RobotState, dt: float) -> tuple:
        """(row count, G, h) at ``st`` in new arrays (:func:`block`), copied from its
        arithmetic's buffers (not through ``capacity`` x 7 zeros)."""
        _export(st, self.sbuf)
        n: int = self._rows(st)
        return n, np.array(self.arith.Gb[:n]), np.array(self.arith.Hb[:n])


@cython.cfunc
def _face_basis(ax: cython.double, ay: cython.double, az: cython.double,
                e: cython.double[6]) -> cython.int:
    """e1 (e[0:3]): world x (or y, when the shaft is near x) made normal to the axis and
    unit; e2 (e[3:6]) = axis x e1."""
    rx: cython.double
    ry: cython.double
    rz: cython.double
    if abs(ax) < 0.9:
        rx = 1.0 - ax * ax
        ry = -ax * ay
        rz = -ax * az
    else:
        rx = -ay * ax
        ry = 1.0 - ay * ay
        rz = -ay * az
    nrm: cython.double = 1.0 / sqrt(rx * rx + ry * ry + rz * rz)
    rx = rx * nrm
    ry = ry * nrm
    rz = rz * nrm
    e[0] = rx
    e[1] = ry
    e[2] = rz
    e[3] = ay * rz - az * ry
    e[4] = az * rx - ax * rz
    e[5] = ax * ry - ay * rx
    return 0


@cython.cclass
class RcmKernel(FixtureKernel):
    """VirtualRCM: the shaft axis inside a polygon of ``m`` sides around the point."""

    p: cython.double[3]
    radius: cython.double
    apothem: cython.double
    cs: cython.double[:, ::1]

    def __init__(self, point, radius: float, apothem: float, cos_sin: np.ndarray) -> None:
        self.args = (point, radius, apothem, cos_sin)
        self.capacity = cos_sin.shape[0]
        self.p = [float(point[0]), float(point[1]), float(point[2])]
        self.radius = radius
        self.apothem = apothem
        self.cs = np.ascontiguousarray(cos_sin, dtype=float).copy()

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        st._closest(self.p)
        ux: cython.double = st.cpt[0] - self.p[0]
        uy: cython.double = st.cpt[1] - self.p[1]
        uz: cython.double = st.cpt[2] - self.p[2]
        e: cython.double[6] = [0.0] * 6
        _face_basis(st.rot[2], st.rot[5], st.rot[8], e)
        rx: cython.double = e[0]
        ry: cython.double = e[1]
        rz: cython.double = e[2]
        sx: cython.double = e[3]
        sy: cython.double = e[4]
        sz: cython.double = e[5]
        k: cython.int
        j: cython.int
        m: cython.int = self.cs.shape[0]
        if r0 + m > G.shape[0]:
            return _ROWS_OVERFLOW
        for k in range(m):
            c: cython.double = self.cs[k, 0]
            s: cython.double = self.cs[k, 1]
            nx: cython.double = c * rx + s * sx
            ny: cython.double = c * ry + s * sy
            nz: cython.double = c * rz + s * sz
            for j in range(7):
                G[r0 + k, j] = nx * st.cjac[j] + ny * st.cjac[7 + j] + nz * st.cjac[14 + j]
            h[r0 + k] = self.apothem - (nx * ux + ny * uy + nz * uz)
        return m

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        return self.radius - rcm_distance(st, self.p[0], self.p[1], self.p[2])

    def face_normals(self, axis) -> np.ndarray:
        """(m, 3) unit normals of the polygon faces in the plane normal to ``axis``."""
        e: cython.double[6] = [0.0] * 6
        _face_basis(float(axis[0]), float(axis[1]), float(axis[2]), e)
        m: cython.int = self.cs.shape[0]
        out = np.zeros((m, 3))
        k: cython.int
        for k in range(m):
            c: cython.double = self.cs[k, 0]
            s: cython.double = self.cs[k, 1]
            out[k, 0] = c * e[0] + s * e[3]
            out[k, 1] = c * e[1] + s * e[4]
            out[k, 2] = c * e[2] + s * e[5]
        return out


@cython.cclass
class InsertionKernel(FixtureKernel):
    """InsertionLimits: min_depth <= depth of the snake base past the point <= max_depth."""

    p: cython.double[3]
    lo: cython.double
    hi: cython.double
    m: cython.double

    def __init__(self, point, min_depth: float, max_depth: float, safety_margin: float) -> None:
        self.args = (point, min_depth, max_depth, safety_margin)
        self.capacity = 2
        self.p = [float(point[0]), float(point[1]), float(point[2])]
        self.lo = min_depth
        self.hi = max_depth
        self.m = safety_margin

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        if r0 + 2 > G.shape[0]:
            return _ROWS_OVERFLOW
        g: cython.double[7] = [0.0] * 7
        st._depth_grad(self.p, g)
        j: cython.int
        for j in range(7):
            G[r0, j] = g[j]
            G[r0 + 1, j] = -g[j]
        depth: cython.double = insertion_depth(st, self.p[0], self.p[1], self.p[2])
        h[r0] = self.hi - self.m - depth
        h[r0 + 1] = depth - self.lo - self.m
        return 2

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        depth: cython.double = insertion_depth(st, self.p[0], self.p[1], self.p[2])
        a: cython.double = depth - self.lo
        b: cython.double = self.hi - depth
        return b if b < a else a


@cython.cclass
class JointBoxKernel(FixtureKernel):
    """A position box lo - q <= dq <= hi - q (+-inf where free): CableLimits,
    JointPositionLimits; margin: the least distance to a finite limit."""

    lo: cython.double[7]
    hi: cython.double[7]

    def __init__(self, lo, hi) -> None:
        self.args = (lo, hi)
        self.capacity = 0
        self.lo = [float(v) for v in lo]
        self.hi = [float(v) for v in hi]

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        j: cython.int
        for j in range(7):
            lb[j] = self.lo[j] - st.qv[j]
            ub[j] = self.hi[j] - st.qv[j]
        return _BOX

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        m: cython.double = _INF
        j: cython.int
        for j in range(7):
            if self.lo[j] != -_INF:
                a: cython.double = st.qv[j] - self.lo[j]
                if a < m:
                    m = a
            if self.hi[j] != _INF:
                b: cython.double = self.hi[j] - st.qv[j]
                if b < m:
                    m = b
        return m


@cython.cclass
class SpeedBoxKernel(FixtureKernel):
    """JointVelocityLimits: |dq_i| <= speed_i * dt; no position margin."""

    speeds: cython.double[7]

    def __init__(self, speeds) -> None:
        self.args = (speeds,)
        self.capacity = 0
        self.speeds = [float(v) for v in speeds]

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        j: cython.int
        for j in range(7):
            s: cython.double = self.speeds[j] * dt
            lb[j] = -s
            ub[j] = s
        return _SPEED_BOX

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        return _INF


@cython.cclass
class ConeKernel(FixtureKernel):
    """ShaftConeFixture: hole_axis . (axis + J_axis dq) >= cos(max - margin)."""

    u: cython.double[3]
    cos_limit: cython.double
    max_angle: cython.double

    def __init__(self, hole_axis, cos_limit: float, max_angle: float) -> None:
        self.args = (hole_axis, cos_limit, max_angle)
        self.capacity = 1
        self.u = [float(hole_axis[0]), float(hole_axis[1]), float(hole_axis[2])]
        self.cos_limit = cos_limit
        self.max_angle = max_angle

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        if r0 + 1 > G.shape[0]:
            return _ROWS_OVERFLOW
        j: cython.int
        for j in range(6):
            G[r0, j] = -(self.u[0] * st.rates[3 * j] + self.u[1] * st.rates[3 * j + 1]
                         + self.u[2] * st.rates[3 * j + 2])
        G[r0, 6] = -0.0
        h[r0] = (self.u[0] * st.rot[2] + self.u[1] * st.rot[5] + self.u[2] * st.rot[8]
                 - self.cos_limit)
        return 1

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        return self.max_angle - axis_angle(st, self.u[0], self.u[1], self.u[2])


@cython.cclass
class PlaneKernel(FixtureKernel):
    """PlaneFixture: normal . (p_body - point) >= 0, body the tip (0) or the snake base (1)."""

    n: cython.double[3]
    p: cython.double[3]
    m: cython.double
    body: cython.int

    def __init__(self, normal, point, safety_margin: float, body: int) -> None:
        self.args = (normal, point, safety_margin, body)
        self.capacity = 1
        self.n = [float(normal[0]), float(normal[1]), float(normal[2])]
        self.p = [float(point[0]), float(point[1]), float(point[2])]
        self.m = safety_margin
        self.body = body

    @cython.ccall
    def constrain(self, st: RobotState, dt: cython.double, G: cython.double[:, ::1],
                  h: cython.double[::1], r0: cython.int, lb: cython.double[::1],
                  ub: cython.double[::1]) -> cython.int:
        if r0 + 1 > G.shape[0]:
            return _ROWS_OVERFLOW
        jac: cython.double[21] = [0.0] * 21
        o: cython.double[3] = [0.0, 0.0, 0.0]
        j: cython.int
        if self.body == 0:
            for j in range(21):
                jac[j] = st.tj[j]
        else:
            for j in range(3):
                o[j] = st.sb[j] - st.fp[j]
            st._point_jac(o, jac)
        for j in range(7):
            G[r0, j] = -(self.n[0] * jac[j] + self.n[1] * jac[7 + j] + self.n[2] * jac[14 + j])
        h[r0] = self.margin(st) - self.m
        return 1

    @cython.ccall
    def margin(self, st: RobotState) -> cython.double:
        if self.body == 0:
            return (self.n[0] * (st.tipv[0] - self.p[0]) + self.n[1] * (st.tipv[1] - self.p[1])
                    + self.n[2] * (st.tipv[2] - self.p[2]))
        return (self.n[0] * (st.sb[0] - self.p[0]) + self.n[1] * (st.sb[1] - self.p[1])
                + self.n[2] * (st.sb[2] - self.p[2]))


def block(kernel: FixtureKernel, st: RobotState, dt: float):
    """(kind, G, h) or (kind, lb, ub) of one fixture's kernel at ``st``, in new arrays:
    the Python path's :meth:`Fixture.constraint`. kind: the row count, BOX or SPEED_BOX."""
    return kernel.block(st, dt)


def block_keys(kernel: FixtureKernel, n: int) -> np.ndarray:
    """The keys (int64, (n,)) of the ``n`` rows of the kernel's last block."""
    out = np.zeros(n, dtype=np.int64)
    if n:
        kernel.row_keys(out, 0, n, 0)
    return out


# ----------------------------------------------------------------------- warm start
KEY_FIXTURE = 1 << 32  # a row's key: its fixture's position times this, plus its key there
_KEY_FIXTURE = cython.declare(cython.longlong, KEY_FIXTURE)


def row_keys(sizes: list, positions: list, keys: list) -> np.ndarray:
    """The QP's row keys (int64): per block b of ``sizes[b]`` rows, made by the fixture at
    position ``positions[b]``, ``positions[b] * KEY_FIXTURE`` plus the row's key in that
    fixture: ``keys[b][i]`` (``row_keys`` of its kernel, or its :class:`Constraint`'s
    ``keys``), or the row's index where ``keys[b]`` is None."""
    total: cython.Py_ssize_t = 0
    b: cython.Py_ssize_t
    i: cython.Py_ssize_t
    n: cython.Py_ssize_t
    for b in range(len(sizes)):
        total += sizes[b]
    out = np.empty(total, dtype=np.int64)
    ov: cython.longlong[::1] = out
    kv: cython.longlong[::1]
    r: cython.Py_ssize_t = 0
    base: cython.longlong
    for b in range(len(sizes)):
        n = sizes[b]
        base = positions[b] * _KEY_FIXTURE
        if keys[b] is None:
            for i in range(n):
                ov[r + i] = base + i
        else:
            kv = np.ascontiguousarray(keys[b], dtype=np.int64)
            if kv.shape[0] != n:
                raise ValueError(f"row_keys: {kv.shape[0]} keys for a block of {n} rows")
            for i in range(n):
                ov[r + i] = base + kv[i]
        r += n
    return out


@cython.cfunc
@cython.boundscheck(False)
@cython.wraparound(False)
def _start_from(st: RobotState, keys: cython.longlong[::1], m: cython.int,
                start: cython.int[::1]) -> cython.int:
    """DAQP's start for the rows ``keys[:m]`` (and the 7 step bounds) from the working
    set ``st`` carries: 7 + m sense bits into ``start``."""
    i: cython.int
    w: cython.int
    for i in range(7):
        start[i] = st.wbox[i]
    for i in range(m):
        start[7 + i] = 0
        for w in range(st.wn):
            if keys[i] == st.wkey[w]:
                start[7 + i] = 1
                break
    return 0


@cython.cfunc
@cython.boundscheck(False)
@cython.wraparound(False)
def _keep_working(st: RobotState, keys: cython.longlong[::1], m: cython.int,
                  working: cython.int[::1]) -> cython.int:
    """The working set (7 + m bits, :func:`_solve_screened`) onto ``st``, by its rows' keys."""
    i: cython.int
    for i in range(7):
        st.wbox[i] = working[i]
    st.wn = 0
    for i in range(m):
        if working[7 + i] != 0 and st.wn < 7:
            st.wkey[st.wn] = keys[i]
            st.wn += 1
    return 0


def start_flags(st: RobotState, keys) -> np.ndarray:
    """DAQP's start (7 + m sense bits, int32) for a QP whose rows have ``keys`` (m,), from
    the working set the state carries (:attr:`RobotState.working_set`)."""
    kv = np.ascontiguousarray(keys, dtype=np.int64)
    m: cython.int = kv.shape[0]
    out = np.zeros(7 + m, dtype=np.intc)
    _start_from(st, kv, m, out)
    return out


def keep_working_set(st: RobotState, keys, working) -> None:
    """Put the working set of a step's solve (``working``: 7 + m bits, the rows' ``keys``
    (m,)) on the step's new state, for the next step; ``working`` None: none (cold)."""
    if working is None:
        _clear_working(st)
        return
    kv = np.ascontiguousarray(keys, dtype=np.int64)
    wv = np.ascontiguousarray(working, dtype=np.intc)
    if wv.shape[0] != 7 + kv.shape[0]:
        raise ValueError(f"keep_working_set: {wv.shape[0]} bits for {kv.shape[0]} rows")
    _keep_working(st, kv, kv.shape[0], wv)


# ----------------------------------------------------------------------- objective
@cython.cclass
class TaskKernel:
    """A secondary task's residual rows ``R dq ~= s`` (at most 7 rows)."""

    args: tuple

    def __reduce__(self):  # pickled (and copied) as its constructor's arguments
        return (type(self), self.args)

    @cython.ccall
    def residual(self, st: RobotState, R: cython.double[:, ::1], s: cython.double[::1]
                 ) -> cython.int:
        raise NotImplementedError


@cython.cclass
class PythonTask(TaskKernel):
    """The kernel of a task written in Python: its ``residual(state)``."""

    task: object

    def __init__(self, task: object) -> None:
        self.args = (task,)
        self.task = task

    @cython.ccall
    def residual(self, st: RobotState, R: cython.double[:, ::1], s: cython.double[::1]
                 ) -> cython.int:
        Rt, st_ = self.task.residual(st)
        Rt = np.asarray(Rt, dtype=float)
        sv = np.asarray(st_, dtype=float)
        n: cython.int = Rt.shape[0]
        if Rt.ndim != 2 or Rt.shape[1] != 7 or n > R.shape[0] or sv.shape != (n,):
            return -1
        i: cython.int
        j: cython.int
        for i in range(n):
            for j in range(7):
                R[i, j] = Rt[i, j]
            s[i] = sv[i]
        return n


@cython.cclass
class CenteringKernel(TaskKernel):
    """ShaftCenteringTask: gain * (u + J_u dq) ~= 0, u the shaft's offset from the point."""

    p: cython.double[3]
    gain: cython.double

    def __init__(self, point, gain: float) -> None:
        self.args = (point, gain)
        self.p = [float(point[0]), float(point[1]), float(point[2])]
        self.gain = gain

    @cython.ccall
    def residual(self, st: RobotState, R: cython.double[:, ::1], s: cython.double[::1]
                 ) -> cython.int:
        st._closest(self.p)
        i: cython.int
        j: cython.int
        for i in range(3):
            for j in range(7):
                R[i, j] = self.gain * st.cjac[7 * i + j]
            s[i] = -self.gain * (st.cpt[i] - self.p[i])
        return 3


@cython.cclass
class PostureKernel(TaskKernel):
    """PostureTask: P (q + dq - target) ~= 0, its target read at each step."""

    task: object
    w: cython.double[7]
    tq: cython.double[7]
    override: cython.bint

    def __init__(self, task: object, weights) -> None:
        self.args = (task, weights)
        self.task = task
        self.w = [float(v) for v in weights]
        self.tq = [0.0] * 7
        self.override = False

    @property
    def overridden(self) -> bool:
        """True while the tick loop feeds the target (:meth:`Step.ticks`), not the task."""
        return bool(self.override)

    @cython.ccall
    def residual(self, st: RobotState, R: cython.double[:, ::1], s: cython.double[::1]
                 ) -> cython.int:
        i: cython.int
        j: cython.int
        if self.override:  # the tick loop's target of this tick (its task is set at the end)
            for i in range(7):
                for j in range(7):
                    R[i, j] = self.w[i] if i == j else 0.0
                s[i] = self.w[i] * (self.tq[i] - st.qv[i])
            return 7
        target = self.task.target
        if target is None:
            return 0
        for i in range(7):
            for j in range(7):
                R[i, j] = self.w[i] if i == j else 0.0
            s[i] = self.w[i] * (float(target[i]) - st.qv[i])
        return 7


@cython.cfunc
@cython.boundscheck(False)  # _objective checked the shapes: P (7, 7), c (7,), R (>= n, 7), s (>= n,)
def _add_gram(P: cython.double[:, ::1], c: cython.double[::1], R: cython.double[:, ::1],
              s: cython.double[::1], n: cython.int) -> cython.int:
    """P += R' R, c -= R' s over the first n rows of R."""
    i: cython.int
    j: cython.int
    r: cython.int
    for i in range(7):
        for j in range(7):
            acc: cython.double = 0.0
            for r in range(n):
                acc = acc + R[r, i] * R[r, j]
            P[i, j] = P[i, j] + acc
        acc2: cython.double = 0.0
        for r in range(n):
            acc2 = acc2 + R[r, i] * s[r]
        c[i] = c[i] - acc2
    return 0


@cython.cfunc
def _objective(st: RobotState, dx: cython.double[3], w2: cython.double[:, ::1], tasks: list,
               P: cython.double[:, ::1], c: cython.double[::1], R: cython.double[:, ::1],
               s: cython.double[::1]) -> cython.int:
    i: cython.int
    j: cython.int
    for i in range(7):
        for j in range(7):
            P[i, j] = (st.tj[i] * st.tj[j] + st.tj[7 + i] * st.tj[7 + j]
                       + st.tj[14 + i] * st.tj[14 + j]) + w2[i, j]
        c[i] = -(st.tj[i] * dx[0] + st.tj[7 + i] * dx[1] + st.tj[14 + i] * dx[2])
    if R.shape[1] != 7 or s.shape[0] < R.shape[0]:
        return -1
    task: TaskKernel
    for task in tasks:
        n: cython.int = task.residual(st, R, s)
        if n < 0 or n > R.shape[0]:
            return -1
        _add_gram(P, c, R, s, n)
    return 0


def objective(st: RobotState, dx, w2, tasks: list) -> tuple:
    """(P, c) of the track-mode objective ``|R dq - dx|^2 + |W dq|^2 + sum |R_t dq - s_t|^2``
    (R the tip Jacobian, w2 = W^2, tasks their :class:`TaskKernel`)."""
    P = np.zeros((7, 7))
    c = np.zeros(7)
    R = np.zeros((7, 7))
    s = np.zeros(7)
    d: cython.double[3] = [float(dx[0]), float(dx[1]), float(dx[2])]
    if _objective(st, d, np.ascontiguousarray(w2, dtype=float), tasks, P, c, R, s) != 0:
        raise ValueError("a task's residual is not (k <= 7, 7) rows and (k,) values")
    return P, c


# ------------------------------------------------------------------------- the step
@cython.cclass
class Step:
    """The common case of :meth:`Controller.step` for one controller's set-up: a track-mode
    step whose state violates no fixture, whose boxes intersect, whose rows are finite,
    which DAQP solves, and whose exact check passes within the halvings. Anything else
    returns None and the controller runs its Python path (the reference, same kernels).
    """

    robot: RobotParams
    robot_obj: object
    kernels: list
    tasks: list
    fixtures: tuple
    nf: cython.int
    dt: cython.double
    max_step: cython.double
    pull_back: cython.double
    max_backtracks: cython.int
    exact_tol: cython.double
    slack: cython.double
    tol: cython.double
    w2: cython.double[:, ::1]
    Gv: cython.double[:, ::1]
    hv: cython.double[::1]
    buv: cython.double[::1]
    blv: cython.double[::1]
    lv: cython.double[::1]
    uv: cython.double[::1]
    Pv: cython.double[:, ::1]
    cv: cython.double[::1]
    Rv: cython.double[:, ::1]
    sv: cython.double[::1]
    G: object
    h: object
    bu: object
    bl: object
    sense: object
    lbox: object
    ubox: object
    P: object
    c: object
    R: object
    s: object
    solve: object
    solve_kwargs: dict
    direct: cython.bint
    primal_tol: cython.double
    sensev: cython.int[::1]
    Wv: cython.double[:, ::1]
    wuv: cython.double[::1]
    wlv: cython.double[::1]
    keepv: cython.int[::1]
    keyv: cython.longlong[::1]
    startv: cython.int[::1]
    workv: cython.int[::1]
    lamv: cython.double[::1]
    itv: cython.int[::1]
    xv: cython.double[::1]
    result_type: object
    state_type: object
    ok: object
    scaled: object
    messages: tuple
    snapshot: object
    steps: cython.long
    busy: cython.int
    c_backtracks: cython.int
    c_t1: cython.double
    c_solve: cython.double

    def __init__(self, robot_obj, kernels: list, tasks: list, fixtures: tuple, dt: float,
                 w2, max_step, pull_back: float, max_backtracks: int, exact_tol: float,
                 slack: float, tol: float, solve, solve_kwargs: dict, direct: bool, result_type,
                 state_type, ok, scaled, messages: tuple, snapshot) -> None:
        self.robot = robot_obj._params
        self.robot_obj = robot_obj
        self.kernels = kernels
        self.tasks = tasks
        self.fixtures = fixtures
        self.nf = len(fixtures)
        self.dt = dt
        self.max_step = -1.0 if max_step is None else max_step
        self.pull_back = pull_back
        self.max_backtracks = max_backtracks
        self.exact_tol = exact_tol
        self.slack = slack
        self.tol = tol
        self.w2 = np.ascontiguousarray(w2, dtype=float).copy()
        self._grow(sum(k.rows for k in kernels) + 8)
        self.lbox = np.zeros(7)
        self.ubox = np.zeros(7)
        self.P = np.zeros((7, 7))
        self.c = np.zeros(7)
        self.R = np.zeros((7, 7))
        self.s = np.zeros(7)
        self.lv = self.lbox
        self.uv = self.ubox
        self.Pv = self.P
        self.cv = self.c
        self.Rv = self.R
        self.sv = self.s
        self.solve = solve
        self.solve_kwargs = solve_kwargs
        # DAQP's C API with the Python path's settings (only primal_tol differs from
        # DAQP's defaults), where this extension holds DAQP's C code; else ``solve``
        self.direct = bool(direct) and daqp_c_version() != ""
        self.primal_tol = solve_kwargs["primal_tol"]
        if set(solve_kwargs) != {"primal_tol"}:
            raise ValueError(f"the step's DAQP call takes primal_tol only, not {sorted(solve_kwargs)}")
        self.xv = np.zeros(7)
        self.itv = np.zeros(1, dtype=np.intc)  # DAQP's iterations in the last step
        self.result_type = result_type
        self.state_type = state_type
        self.ok = ok
        self.scaled = scaled
        self.messages = messages
        self.snapshot = snapshot
        self.steps = 0
        self.busy = 0
        self.c_backtracks = 0
        self.c_t1 = 0.0
        self.c_solve = 0.0

    @property
    def fixture_kernels(self) -> tuple:
        """The kernel of each fixture, in order (PythonFixture: its Python methods)."""
        return tuple(self.kernels)

    @property
    def task_kernels(self) -> tuple:
        """The kernel of each task, in order (PythonTask: its Python residual)."""
        return tuple(self.tasks)

    @property
    def rows(self) -> int:
        """How many rows the step's buffers hold."""
        return self.G.shape[0]

    @property
    def calls_daqp_c(self) -> bool:
        """True when the step calls DAQP's C API compiled into this extension, False when
        it calls ``solve`` (daqp's Python binding)."""
        return bool(self.direct)

    @property
    def compiled_steps(self) -> int:
        """How many steps this kernel finished (not handed to the Python path)."""
        return self.steps

    def _grow(self, cap: int) -> None:
        self.G = np.zeros((cap, 7))
        self.h = np.zeros(cap)
        self.bu = np.zeros(cap + 7)
        self.bl = np.zeros(cap + 7)
        self.sense = np.zeros(cap + 7, dtype=np.intc)
        self.sensev = self.sense
        self.Wv = np.zeros((cap, 7))  # the screened solve's rows (_solve_screened)
        self.wuv = np.zeros(cap + 7)
        self.wlv = np.zeros(cap + 7)
        self.keepv = np.zeros(cap, dtype=np.intc)
        self.keyv = np.zeros(cap, dtype=np.int64)  # the rows' keys (the warm start)
        self.startv = np.zeros(cap + 7, dtype=np.intc)
        self.workv = np.zeros(cap + 7, dtype=np.intc)
        self.lamv = np.zeros(cap + 7)
        self.Gv = self.G
        self.hv = self.h
        self.buv = self.bu
        self.blv = self.bl

    def step(self, q, target, tip):
        """The step's result, or None: run the Python path."""
        if self.busy:  # another thread inside this kernel: its buffers are in use
            return None
        self.busy = 1
        try:
            return self._step(q, target, tip)
        finally:
            self.busy = 0

    @cython.cfunc
    def _step(self, q, target, tip) -> object:
        t0: cython.double = _perf_counter()
        st: RobotState
        if isinstance(q, RobotState):
            st = q
        else:
            st = self.robot_obj.state(q, measured=True)
        tg: cython.double[3] = [0.0, 0.0, 0.0]
        tp: cython.double[3] = [0.0, 0.0, 0.0]
        i: cython.int
        j: cython.int
        if _read(target, 3, tg) != 0:
            return None  # the Python path validates (and copies) it
        if tip is None:
            for i in range(3):
                tp[i] = st.tipv[i]
        elif _read(tip, 3, tp) != 0:
            return None
        for i in range(3):
            if not (isfinite(tg[i]) and isfinite(tp[i])):
                return None
        dx: cython.double[3] = [0.0, 0.0, 0.0]
        _tip_motion(tp, tg, self.max_step, dx)

        dq: cython.double[7] = [0.0] * 7
        new_obj = self._core(st, dx, dq)
        if new_obj is None:
            return None
        new: RobotState = new_obj
        backtracks: cython.int = self.c_backtracks
        t1: cython.double = self.c_t1
        solve_time: cython.double = self.c_solve
        dq_arr = _vec(dq, 7)
        q_arr = _vec(new.qv, 7)
        err: cython.double = distance3(tg[0], tg[1], tg[2], tp[0], tp[1], tp[2])
        result = self.result_type.__new__(self.result_type)
        d: dict = result.__dict__  # (typed: plain dict stores)
        d["dq"] = dq_arr
        d["q"] = q_arr
        if backtracks:
            d["status"] = self.scaled
            d["message"] = (self.messages[backtracks] if backtracks < len(self.messages) else
                            f"step halved {backtracks} time(s) by the exact check")
        else:
            d["status"] = self.ok
            d["message"] = ""
        d["state"] = new
        d["tip_error"] = err
        d["violated"] = ()
        d["conflicting"] = ()
        d["backtracks"] = backtracks
        d["build_time"] = t1 - t0
        d["solve_time"] = solve_time
        d["_lazy"] = (self.snapshot, st, _vec(tg, 3), None if tip is None else _vec(tp, 3))
        d["step_time"] = _perf_counter() - t0
        self.steps += 1
        return result


    @cython.cfunc
    def _core(self, st: RobotState, dx: cython.double[3], dq: cython.double[7]) -> object:
        """The step from ``st`` for the tip motion ``dx``: the new state (its margins
        cached), ``dq`` written, ``c_backtracks`` / ``c_t1`` / ``c_solve`` set; or None: the
        Python path. No Python object is made but the new state (the tick loop's step)."""
        i: cython.int
        j: cython.int
        # rows, boxes and margins
        G: cython.double[:, ::1] = self.Gv
        h: cython.double[::1] = self.hv
        lbox: cython.double[::1] = self.lv
        ubox: cython.double[::1] = self.uv
        inf: cython.double = _INF
        lb: cython.double[7] = [0.0] * 7
        ub: cython.double[7] = [0.0] * 7
        pos_lb: cython.double[7] = [0.0] * 7
        pos_ub: cython.double[7] = [0.0] * 7
        for j in range(7):
            lb[j] = pos_lb[j] = -inf
            ub[j] = pos_ub[j] = inf
        m: cython.int = 0
        k: cython.int
        kern: FixtureKernel
        keys: cython.longlong[::1] = self.keyv
        pos: cython.longlong = 0
        for kern in self.kernels:
            k = kern.constrain(st, self.dt, G, h, m, lbox, ubox)
            if k >= 0:
                if k > 0:
                    kern.row_keys(keys, m, k, pos * _KEY_FIXTURE)
                m += k
            elif k == _BOX or k == _SPEED_BOX:
                for j in range(7):
                    if lbox[j] != lbox[j] or ubox[j] != ubox[j]:
                        return None  # a NaN bound: the Python path names the fixture
                    if k == _BOX:
                        if lbox[j] > pos_lb[j]:
                            pos_lb[j] = lbox[j]
                        if ubox[j] < pos_ub[j]:
                            pos_ub[j] = ubox[j]
                    else:
                        if lbox[j] > lb[j]:
                            lb[j] = lbox[j]
                        if ubox[j] < ub[j]:
                            ub[j] = ubox[j]
            else:  # more rows than the buffers hold: larger ones from the next step on
                self._grow(2 * G.shape[0])
                return None
            pos += 1
        margins = st.margins if st.mfix is not None and st.mfix is self.fixtures else None
        margin0: cython.double[64] = [0.0] * 64
        if self.nf > 64:
            return None
        f: cython.int = 0
        if margins is None:
            mlist = []
            for kern in self.kernels:
                margin0[f] = kern.margin(st)
                mlist.append(margin0[f])
                f += 1
            margins = tuple(mlist)
        else:
            for f in range(self.nf):
                margin0[f] = margins[f]
        for f in range(self.nf):
            if not margin0[f] >= -self.exact_tol:
                return None  # a violated fixture (or a NaN margin): recovery, in Python
        for j in range(7):
            # the speed box bounds the step; the position boxes only forbid moving out
            a: cython.double = pos_lb[j] if pos_lb[j] < 0.0 else 0.0
            b: cython.double = pos_ub[j] if pos_ub[j] > 0.0 else 0.0
            if a > lb[j]:
                lb[j] = a
            if b < ub[j]:
                ub[j] = b
            if pos_lb[j] > pos_ub[j] or not lb[j] <= ub[j]:
                return None  # boxes that do not intersect (or NaN): in Python
        for i in range(m):
            for j in range(7):
                if not isfinite(G[i, j]):
                    return None
            if h[i] != h[i]:
                return None
            if h[i] < 0.0:
                h[i] = self.pull_back * h[i]  # a row the state is slightly outside
        if _objective(st, dx, self.w2, self.tasks, self.Pv, self.cv, self.Rv, self.sv) != 0:
            return None
        self.c_t1 = _perf_counter()

        # one DAQP solve, as solvers._daqp_direct calls it
        bu: cython.double[::1] = self.buv
        bl: cython.double[::1] = self.blv
        for j in range(7):
            bu[j] = ub[j] if isfinite(ub[j]) else 1e30
            bl[j] = lb[j] if isfinite(lb[j]) else -1e30
        for i in range(m):
            bu[7 + i] = h[i]
            bl[7 + i] = -1e30
        xs: cython.double[::1] = self.xv
        flag: cython.int
        ts: cython.double = _perf_counter()
        # DAQP as the Python path's "daqp" backend calls it (daqp_solve_rows), its rows screened
        # from the working set the state carries (the warm start)
        _start_from(st, keys, m, self.startv)
        try:
            flag = _solve_screened(self.Pv, self.cv, G, bu, bl, 7, m, self.Wv, self.wuv, self.wlv,
                                   self.sensev, self.keepv, self.primal_tol,
                                   None if self.direct else self.solve, xs, self.startv,
                                   self.workv, self.lamv, self.itv)
        except Exception:
            return None
        self.c_solve = _perf_counter() - ts
        if flag != 1 and flag != 2:
            return None  # the Python path retries, falls back to quadprog, or holds
        for j in range(7):
            v: cython.double = xs[j]
            if not isfinite(v):
                return None
            if v < lb[j] or lb[j] != lb[j]:
                v = lb[j]
            if v > ub[j] or ub[j] != ub[j]:
                v = ub[j]
            dq[j] = v

        # the exact check, halving the step
        lo: cython.double = self.robot.lo
        hi: cython.double = self.robot.hi
        recovering: cython.bint = not (lo <= st.qv[6] <= hi)
        slack: cython.double = self.slack if recovering else self.tol
        backtracks: cython.int = 0
        new: RobotState = _new_state(self.state_type)
        new_margins: cython.double[64] = [0.0] * 64
        while True:
            for j in range(7):
                new.qv[j] = st.qv[j] + dq[j]
            cable: cython.double = new.qv[6]
            if not (lo - slack <= cable <= hi + slack):
                return None  # the model refuses it: the Python path says so
            self.robot._fill(new)
            good: cython.bint = True
            f = 0
            for kern in self.kernels:
                mv: cython.double = kern.margin(new)
                new_margins[f] = mv
                need: cython.double = margin0[f] if margin0[f] < -self.exact_tol else -self.exact_tol
                if not mv >= need:
                    good = False
                    break
                f += 1
            if good:
                break
            if backtracks == self.max_backtracks:
                return None  # the interior step, in Python
            for j in range(7):
                dq[j] = 0.5 * dq[j]
            backtracks += 1
        new.mfix = self.fixtures
        new.margins = tuple([new_margins[f] for f in range(self.nf)])
        _keep_working(new, keys, m, self.workv)
        self.c_backtracks = backtracks
        return new

    def ticks(self, fallback, st0, k0: int, n: int, dt: float, targets, at, posture,
              postures, plant_params, qp, box, half: float, cable: float, same_robot: bool,
              true_state_fn, plan_state_fn, point, axis, codes: dict,
              out_f, out_q, out_enc, out_code) -> tuple:
        """``n`` ticks of the closed loop (:mod:`rcmsnake.simulation.tickloop`) from the
        planning state ``st0``, ticks ``k0 .. k0 + n - 1``: per tick the target (row of
        ``targets`` (n, 3), or ``at(t)``), the posture target (row of ``postures`` (n, 7)
        into the :class:`PostureKernel` ``posture``), this step (or ``fallback(i, state,
        target)``, the Python path, where it returns None), the kinematic plant (``qp``
        (7,) its encoders, updated in place; ``box`` (4, 7): the speed box's low and high
        per tick, the joint limits' low and high; ``half`` half the cable dead band,
        ``cable`` the effective cable; ``plant_params`` its kinematics), the true state, the
        next planning state, and the log: ``out_f`` (n, 12) t, true tip (3), target (3),
        tip error, RCM distance, insertion depth, angle to ``axis`` (NaN: none), step time;
        ``out_q`` (n, 7) the true q; ``out_enc`` (n, 7) the encoders; ``out_code`` (n,) the
        status (0 ok, 1 scaled, else ``codes[result.status]``).

        The same operations, in the same order, as ``run_loop`` with a
        :class:`~rcmsnake.simulation.plants.KinematicPlant` (no lag, no noise), no sensor
        and no fault. Returns (the planning state after the last tick, the effective cable).
        """
        if self.busy:
            raise RuntimeError("the compiled step is in use by another thread")
        self.busy = 1
        try:
            return self._ticks(fallback, st0, k0, n, dt, targets, at, posture, postures,
                               plant_params, qp, box, half, cable, same_robot, true_state_fn,
                               plan_state_fn, point, axis, codes, out_f, out_q, out_enc, out_code)
        finally:
            self.busy = 0

    @cython.cfunc
    def _ticks(self, fallback, st0, k0: cython.long, n: cython.long, dt: cython.double,
               targets, at, posture, postures, plant_params, qp, box, half: cython.double,
               cable: cython.double, same_robot: cython.bint, true_state_fn, plan_state_fn,
               point, axis, codes: dict, out_f, out_q, out_enc, out_code) -> tuple:
        st: RobotState = st0
        pp: RobotParams = plant_params
        pk: PostureKernel = None
        if posture is not None:
            pk = posture
        F: cython.double[:, ::1] = out_f
        Q: cython.double[:, ::1] = out_q
        E: cython.double[:, ::1] = out_enc
        C: cython.int[::1] = out_code
        B: cython.double[:, ::1] = box
        qv: cython.double[::1] = qp
        T: cython.double[:, ::1]
        PT: cython.double[:, ::1]
        has_targets: cython.bint = targets is not None
        has_postures: cython.bint = postures is not None and pk is not None
        if has_targets:
            T = targets
        if has_postures:
            PT = postures
        p: cython.double[3] = [0.0, 0.0, 0.0]
        u: cython.double[3] = [0.0, 0.0, 0.0]
        _read3(point, p)
        has_axis: cython.bint = axis is not None
        if has_axis:
            _read3(axis, u)
        tg: cython.double[3] = [0.0, 0.0, 0.0]
        dx: cython.double[3] = [0.0, 0.0, 0.0]
        dq: cython.double[7] = [0.0] * 7
        tq: cython.double[7] = [0.0] * 7
        qs: cython.double[7] = [0.0] * 7  # the step's q
        i: cython.long
        j: cython.int
        t: cython.double
        t0: cython.double
        code: cython.int
        plant_tol: cython.double = self.tol
        new: RobotState
        ts: RobotState
        same: cython.bint
        step_time: cython.double
        if pk is not None and has_postures:
            pk.override = True
        try:
            for i in range(n):
                t = (k0 + i + 1) * dt
                # 1. the target (and the posture target) at the end of the tick
                target_obj = None
                if has_targets:
                    for j in range(3):
                        tg[j] = T[i, j]
                else:
                    target_obj = at(t)
                    if _read(target_obj, 3, tg) != 0:
                        tg[0] = tg[1] = tg[2] = math.nan  # not a float64 3-vector: in Python
                if has_postures:
                    for j in range(7):
                        pk.tq[j] = PT[i, j]
                # 2. the step: compiled, else the Python path (which validates the target)
                t0 = _perf_counter()
                new_obj = None
                if (isfinite(tg[0]) and isfinite(tg[1]) and isfinite(tg[2]) and isfinite(st.tipv[0])
                        and isfinite(st.tipv[1]) and isfinite(st.tipv[2])):
                    _tip_motion(st.tipv, tg, self.max_step, dx)
                    new_obj = self._core(st, dx, dq)
                if new_obj is not None:
                    new = new_obj
                    code = 1 if self.c_backtracks else 0
                    for j in range(7):
                        qs[j] = new.qv[j]
                    self.steps += 1
                    step_time = _perf_counter() - t0
                else:
                    result = fallback(i, st, _vec(tg, 3) if target_obj is None else target_obj)
                    if target_obj is not None:
                        _read3(target_obj, tg)
                    new = result.state
                    if _read(result.dq, 7, dq) != 0:
                        for j in range(7):
                            dq[j] = float(result.dq[j])
                    if _read(result.q, 7, qs) != 0:
                        for j in range(7):
                            qs[j] = float(result.q[j])
                    code = codes[result.status]
                    step_time = result.step_time
                # 3. the kinematic plant (KinematicPlant.apply: the speed box, the joint limits)
                for j in range(7):
                    qv[j] = _clip1(qv[j] + _clip1(dq[j], B[0, j], B[1, j]), B[2, j], B[3, j])
                motor: cython.double = qv[6]
                if motor - cable > half:
                    cable = motor - half
                elif cable - motor > half:
                    cable = motor + half
                # 4. the true state (KinematicPlant.true_q / true_state)
                for j in range(6):
                    tq[j] = qv[j]
                c: cython.double = cable
                if pp.lo > c:
                    c = pp.lo
                if pp.hi < c:
                    c = pp.hi
                tq[6] = c
                ts = None
                same = same_robot
                if same:  # the plant is where the step's new state is: that state, not a copy
                    for j in range(7):
                        if tq[j] != new.qv[j]:
                            same = False
                            break
                if same:
                    ts = new
                elif (isfinite(tq[0]) and isfinite(tq[1]) and isfinite(tq[2]) and isfinite(tq[3])
                        and isfinite(tq[4]) and isfinite(tq[5]) and isfinite(tq[6])
                        and pp.lo - plant_tol <= tq[6] <= pp.hi + plant_tol):
                    ts = _new_state(RobotState)
                    for j in range(7):
                        ts.qv[j] = tq[j]
                    pp._fill(ts)
                else:
                    ts = true_state_fn(_vec(tq, 7))
                # 5. the next planning state: the step's when the plant did exactly as commanded
                same = same_robot
                if same:
                    for j in range(7):
                        if qv[j] != qs[j]:
                            same = False
                            break
                if same:
                    st = new
                else:
                    for j in range(7):
                        tq[j] = qv[j]
                    if (isfinite(tq[0]) and isfinite(tq[1]) and isfinite(tq[2]) and isfinite(tq[3])
                            and isfinite(tq[4]) and isfinite(tq[5]) and isfinite(tq[6])
                            and self.robot.lo - self.slack <= tq[6] <= self.robot.hi + self.slack):
                        st = _new_state(RobotState)
                        for j in range(7):
                            st.qv[j] = tq[j]
                        self.robot._fill(st)
                    else:
                        st = plan_state_fn(_vec(tq, 7))
                # 6. the log
                F[i, 0] = t
                for j in range(3):
                    F[i, 1 + j] = ts.tipv[j]
                    F[i, 4 + j] = tg[j]
                F[i, 7] = distance3(ts.tipv[0], ts.tipv[1], ts.tipv[2], tg[0], tg[1], tg[2])
                F[i, 8] = rcm_distance(ts, p[0], p[1], p[2])
                F[i, 9] = insertion_depth(ts, p[0], p[1], p[2])
                F[i, 10] = axis_angle(ts, u[0], u[1], u[2]) if has_axis else math.nan
                F[i, 11] = step_time
                for j in range(7):
                    Q[i, j] = ts.qv[j]
                    E[i, j] = qv[j]
                C[i] = code
        finally:
            if pk is not None:
                pk.override = False
        return st, cable


# ------------------------------------------------------------------------------ DAQP
def _qp_arrays(who: str, H, f, A, bu, bl) -> tuple:
    """H, f, A, bupper, blower as contiguous float64 arrays; a ValueError naming ``who``
    where their shapes do not fit (n, n), (n,), (mA, n) and n + mA bounds."""
    Hc = np.ascontiguousarray(H, dtype=np.float64)
    fc = np.ascontiguousarray(f, dtype=np.float64)
    Ac = np.ascontiguousarray(A, dtype=np.float64)
    buc = np.ascontiguousarray(bu, dtype=np.float64)
    blc = np.ascontiguousarray(bl, dtype=np.float64)
    n = fc.shape[0] if fc.ndim == 1 else -1
    if (n < 1 or Hc.shape != (n, n) or Ac.ndim != 2 or Ac.shape[1] != n
            or buc.shape != (n + Ac.shape[0],) or blc.shape != buc.shape):
        raise ValueError(f"{who}: H {Hc.shape}, f {fc.shape}, A {Ac.shape}, bupper "
                         f"{buc.shape}, blower {blc.shape} do not fit (n, n), (n,), (mA, n) "
                         "and n + mA bounds")
    return Hc, fc, Ac, buc, blc


def daqp_solve(H, f, A, bu, bl, sense, primal_tol: float) -> tuple:
    """(x, exit flag) of DAQP's ``daqp_quadprog`` compiled into this extension (see
    :func:`daqp_c_version`) for ``min 1/2 x'Hx + f'x  s.t.  bl[:n] <= x <= bu[:n],
    bl[n:] <= A x <= bu[n:]``: the call the compiled step makes, with DAQP's default
    settings but ``primal_tol``. The Python path's ``"daqp"`` backend calls this where the
    extension holds DAQP, so both paths run the same DAQP code. ``sense`` (n + mA int32
    zeros) may be written by DAQP, as by ``daqp.solve``."""
    if not daqp_c_version():
        raise RuntimeError("this build of rcmsnake holds no DAQP C code (use daqp.solve)")
    Hc, fc, Ac, buc, blc = _qp_arrays("daqp_solve", H, f, A, bu, bl)
    sc = np.ascontiguousarray(sense, dtype=np.intc)
    n: cython.int = fc.shape[0]
    if sc.shape != buc.shape:
        raise ValueError(f"daqp_solve: sense {sc.shape} and bupper {buc.shape} do not fit")
    x = np.empty(n)
    Hv: cython.double[:, ::1] = Hc
    fv: cython.double[::1] = fc
    Av: cython.double[:, ::1] = Ac
    buv: cython.double[::1] = buc
    blv: cython.double[::1] = blc
    sv: cython.int[::1] = sc
    xv: cython.double[::1] = x
    mA: cython.int = Av.shape[0]
    flag: cython.int = rcm_daqp_solve(cython.address(Hv[0, 0]), cython.address(fv[0]),
                                      cython.address(Av[0, 0]) if mA else cython.NULL,
                                      cython.address(buv[0]), cython.address(blv[0]),
                                      cython.address(sv[0]), n, mA, primal_tol,
                                      cython.address(xv[0]), cython.NULL, cython.NULL)
    return x, flag


SCREEN = 0.005  # the screen's threshold (_solve_screened)
_SCREEN = cython.declare(cython.double, SCREEN)
_SCREEN_ROUNDS = cython.declare(cython.int, 2)  # solves with rows left out, at most


@cython.cfunc
@cython.boundscheck(False)
@cython.wraparound(False)
def _solve_screened(P: cython.double[:, ::1], c: cython.double[::1], G: cython.double[:, ::1],
                    bu: cython.double[::1], bl: cython.double[::1], n: cython.int, m: cython.int,
                    W: cython.double[:, ::1], wu: cython.double[::1], wl: cython.double[::1],
                    sense: cython.int[::1], keep: cython.int[::1], primal_tol: cython.double,
                    binding: object, x: cython.double[::1], start: cython.int[::1],
                    working: cython.int[::1], lam: cython.double[::1],
                    iters: cython.int[::1]) -> cython.int:
    """DAQP on ``min 1/2 x'Px + c'x  s.t.  bl[:n] <= x <= bu[:n],  bl[n:] <= G x <= bu[n:]``
    (m rows) with its rows screened (README, "Fast path", "The QP's rows are screened"): a
    one-sided row (``bl[n + i] <= -1e30``) whose slack ``bu[n + i]`` exceeds ``SCREEN``
    times the most the box ``bl[:n], bu[:n]`` lets its left side move, ``sum_j |G_ij|
    max(|bl_j|, |bu_j|)`` (with more than 16 variables: no row), is left out of the first
    solve, and every row left out is checked at its solution: those it violates join the
    next solve, until none does (the solution then solves the whole problem: a
    relaxation's optimum that is feasible is the optimum). After ``_SCREEN_ROUNDS`` solves
    with rows left out, or where one finds no solution, the whole problem is solved; so
    the exit flag is the whole problem's, or 1 where the whole problem's solve would have
    failed but its relaxation's optimum satisfies every row. Rows go to DAQP in their
    order, through ``W``, ``wu``, ``wl`` (as large as ``G``, ``bu``, ``bl``; ``sense`` and
    ``keep`` too). DAQP's C API (``binding`` None) or ``binding`` (daqp.solve); x into
    ``x`` (undefined where the flag is not 1 or 2), DAQP's exit flag returned.

    The warm start (README, "Each step starts DAQP where the last one ended"): ``start``
    (n + m) marks the bounds DAQP's working set starts with, in DAQP's sense bits (1 the
    upper bound, 3 the lower; 0 none). A marked row is never screened out; a mark on an
    infinite bound is ignored. Any start gives the same optimum (P is positive definite),
    to DAQP's rounding: it changes how many iterations DAQP takes, not where it ends.
    ``working`` (n + m) receives the final working set in the same bits (the sign of
    DAQP's multipliers, ``lam``: n + m doubles of scratch), all 0 where no solution;
    ``iters[0]`` the iterations of DAQP's solves, summed."""
    i: cython.int
    j: cython.int
    k: cython.int
    added: cython.int
    flag: cython.int
    reach: cython.double
    v: cython.double
    box: cython.double[16] = [0.0] * 16  # max(|bl_j|, |bu_j|); more than 16 variables: no screening
    for j in range(n if n <= 16 else 0):
        box[j] = fabs(bu[j]) if fabs(bu[j]) >= fabs(bl[j]) else fabs(bl[j])
    for i in range(m):
        reach = _INF
        if n <= 16:
            reach = 0.0
            for j in range(n):
                reach += fabs(G[i, j]) * box[j]
        keep[i] = 0 if (bu[n + i] > _SCREEN * reach and bl[n + i] <= -1e30
                        and start[n + i] == 0) else 1  # NaN: kept
    for j in range(n):
        wu[j] = bu[j]
        wl[j] = bl[j]
    rounds: cython.int = 0
    iters[0] = 0
    while True:
        k = 0
        for i in range(m):
            if keep[i]:
                for j in range(n):
                    W[k, j] = G[i, j]
                wu[n + k] = bu[n + i]
                wl[n + k] = bl[n + i]
                sense[n + k] = _start_bit(start[n + i], bu[n + i], bl[n + i])
                k += 1
        for j in range(n):
            sense[j] = _start_bit(start[j], bu[j], bl[j])
        if binding is None:
            if cython.compiled:
                flag = rcm_daqp_solve(cython.address(P[0, 0]), cython.address(c[0]),
                                      cython.address(W[0, 0]) if k else cython.NULL,
                                      cython.address(wu[0]), cython.address(wl[0]),
                                      cython.address(sense[0]), n, k, primal_tol,
                                      cython.address(x[0]), cython.address(lam[0]),
                                      cython.address(iters[0]))
            else:
                raise RuntimeError("this build of rcmsnake holds no DAQP C code (use daqp.solve)")
        else:
            xb, _, flag, info = binding(np.asarray(P), np.asarray(c), np.asarray(W)[:k],
                                        np.asarray(wu)[:n + k], np.asarray(wl)[:n + k],
                                        np.asarray(sense)[:n + k], primal_tol=primal_tol)
            iters[0] += int(info["iterations"])
            if flag == 1 or flag == 2:
                for j in range(n):
                    x[j] = float(xb[j])
                multipliers = info["lam"]
                for i in range(n + k):
                    lam[i] = float(multipliers[i])
        if k == m:
            break
        rounds += 1
        if flag == 1 or flag == 2:
            added = 0
            for i in range(m):
                if not keep[i]:
                    v = 0.0
                    for j in range(n):
                        v += G[i, j] * x[j]
                    if not bl[n + i] <= v <= bu[n + i]:
                        keep[i] = 1
                        added += 1
            if added == 0:
                break
        if rounds >= _SCREEN_ROUNDS or not (flag == 1 or flag == 2):
            for i in range(m):
                keep[i] = 1
    # the working set, by the sign of each kept bound's multiplier
    for i in range(n + m):
        working[i] = 0
    if flag == 1 or flag == 2:
        for j in range(n):
            working[j] = _lam_bit(lam[j])
        k = 0
        for i in range(m):
            if keep[i]:
                working[n + i] = _lam_bit(lam[n + k])
                k += 1
    return flag


@cython.cfunc
@cython.inline
def _lam_bit(lam: cython.double) -> cython.int:
    """A bound's place in DAQP's final working set, in its sense bits, by the sign of its
    multiplier: 1 the upper bound active, 3 the lower, 0 neither."""
    return 1 if lam > 0.0 else (3 if lam < 0.0 else 0)


@cython.cfunc
@cython.inline
def _start_bit(mark: cython.int, bu: cython.double, bl: cython.double) -> cython.int:
    """DAQP's sense for a bound marked ``mark`` (0, 1 upper, 3 lower): 0 where that side
    is infinite (or NaN)."""
    if mark == 1 and bu < 1e30:
        return 1
    if mark == 3 and bl > -1e30:
        return 3
    return 0


def daqp_solve_rows(H, f, A, bu, bl, primal_tol: float, binding=None, start=None) -> tuple:
    """(x, exit flag, working set, iterations) of DAQP on ``min 1/2 x'Hx + f'x  s.t.  bl[:n] <= x <=
    bu[:n], bl[n:] <= A x <= bu[n:]`` with its rows screened and warm started from
    ``start`` (n + m DAQP sense bits, None: cold; :func:`_solve_screened`, as the compiled
    step solves): DAQP's C API compiled into this extension, or ``binding`` (daqp.solve)
    where given. The working set: n + m int32 of the same bits; iterations: DAQP's, over
    the screen's solves. The Python path's ``"daqp"`` backend."""
    Hc, fc, Ac, buc, blc = _qp_arrays("daqp_solve_rows", H, f, A, bu, bl)
    n: cython.int = fc.shape[0]
    if binding is None and not daqp_c_version():
        raise RuntimeError("this build of rcmsnake holds no DAQP C code (use daqp.solve)")
    m: cython.int = Ac.shape[0]
    if start is None:
        st = np.zeros(n + m, dtype=np.intc)
    else:
        st = np.ascontiguousarray(start, dtype=np.intc)
        if st.shape != (n + m,):
            raise ValueError(f"daqp_solve_rows: start {st.shape} for {n + m} bounds")
    x = np.zeros(n)
    W = np.zeros((max(m, 1), n))
    working = np.zeros(n + m, dtype=np.intc)
    its = np.zeros(1, dtype=np.intc)
    flag: cython.int = _solve_screened(Hc, fc, Ac if m else np.zeros((1, n)), buc, blc, n, m, W,
                                       np.zeros(n + m), np.zeros(n + m),
                                       np.zeros(n + m, dtype=np.intc), np.zeros(max(m, 1), dtype=np.intc),
                                       primal_tol, binding, x, st, working, np.zeros(n + m), its)
    return x, flag, working, int(its[0])


# ---------------------------------------------------------------------- plant helpers
def clip(x, lo, hi, add=None) -> np.ndarray:
    """``np.minimum(np.maximum(x + add, lo), hi)`` for 7-vectors of float64, as a new array."""
    xs: cython.double[7] = [0.0] * 7
    ls: cython.double[7] = [0.0] * 7
    hs: cython.double[7] = [0.0] * 7
    adds: cython.double[7] = [0.0] * 7
    k: cython.int
    if (_read(x, 7, xs) == 0 and _read(lo, 7, ls) == 0 and _read(hi, 7, hs) == 0
            and (add is None or _read(add, 7, adds) == 0)):
        for k in range(7):
            xs[k] = _clip1(xs[k] + adds[k] if add is not None else xs[k], ls[k], hs[k])
        return _vec(xs, 7)
    xv: cython.double[::1] = x
    lov: cython.double[::1] = lo
    hiv: cython.double[::1] = hi
    n: cython.Py_ssize_t = xv.shape[0]
    if lov.shape[0] != n or hiv.shape[0] != n:
        raise ValueError("clip: arrays of different lengths")
    out = np.empty(n)
    ov: cython.double[::1] = out
    av: cython.double[::1]
    i: cython.Py_ssize_t
    if add is not None:
        av = add
        if av.shape[0] != n:
            raise ValueError("clip: arrays of different lengths")
    for i in range(n):
        ov[i] = _clip1(xv[i] + av[i] if add is not None else xv[i], lov[i], hiv[i])
    return out


@cython.cfunc
@cython.inline
def _clip1(v: cython.double, a: cython.double, b: cython.double) -> cython.double:
    """``min(max(v, a), b)`` as numpy's maximum and minimum: a NaN operand is the result."""
    if v != v or a != a:
        v = v if v != v else a
    elif a > v:
        v = a
    if v != v or b != b:
        v = v if v != v else b
    elif b < v:
        v = b
    return v


# ------------------------------------------------------------------------- log rows
def csv_block(rows) -> object:
    """A list of log rows (tuples of floats ending in a status string) as ``csv.writer``
    writes them, each float formatted as ``format(x, ".9g")`` (both through
    ``PyOS_double_to_string``), each line ended by ``"\\r\\n"``: one call per block of
    ticks where this file is compiled. None where it runs as Python, and for rows holding
    anything else or a status ``csv`` would quote: the caller then formats them with the
    csv module (the same text)."""
    if not cython.compiled or type(rows) is not list:
        return None
    return _csv_c(rows)


def csv_matrix(times: list, values, statuses: list, tails) -> object:
    """Log rows given as columns -- ``times`` (n floats), ``values`` (n, m) float64, the
    ``statuses`` (n str) and optional ``tails`` (n str appended to each line as they are,
    or None) -- as :func:`csv_block` writes the rows ``(times[i], *values[i], statuses[i])``
    (then ``tails[i]``): the same text, without the tuples. None where this file runs as
    Python or a status ``csv`` would quote."""
    if not cython.compiled:
        return None
    return _csv_m(times, values, statuses, tails)


@cython.cfunc
def _csv_m(times: list, values, statuses: list, tails) -> object:
    V: cython.double[:, ::1] = np.ascontiguousarray(values, dtype=np.float64)
    n: cython.Py_ssize_t = V.shape[0]
    m: cython.Py_ssize_t = V.shape[1]
    if len(times) != n or len(statuses) != n or (tails is not None and len(tails) != n):
        raise ValueError("csv_matrix: columns of different lengths")
    cap: cython.Py_ssize_t = 32 * (m + 2) * (n + 1) + 64
    size: cython.Py_ssize_t = 0
    buf: cython.p_char = cython.cast(cython.p_char, PyMem_Malloc(cap))
    if buf == cython.NULL:
        raise MemoryError()
    r: cython.Py_ssize_t
    j: cython.Py_ssize_t
    i: cython.Py_ssize_t
    tlen: cython.Py_ssize_t = 0
    v: cython.double
    text: cython.p_const_char
    owned: cython.p_char
    grown: cython.p_char
    try:
        for r in range(n):
            for j in range(m + 3):
                owned = cython.NULL
                if j <= m:
                    if j == 0:
                        t = times[r]
                        if not isinstance(t, float):
                            return None
                        v = cython.cast(cython.double, t)
                    else:
                        v = V[r, j - 1]
                    owned = PyOS_double_to_string(v, 103, 9, 0, cython.NULL)  # 103: 'g'
                    text = owned
                    tlen = 0
                    while text[tlen] != 0:
                        tlen += 1
                elif j == m + 1:
                    st = statuses[r]
                    if type(st) is not str:
                        return None
                    text = PyUnicode_AsUTF8AndSize(st, cython.address(tlen))
                    for i in range(tlen):
                        if text[i] == 44 or text[i] == 34 or text[i] == 13 or text[i] == 10:
                            return None  # , " CR LF: csv quotes the field
                else:
                    if tails is None:
                        tlen = 0
                        text = cython.NULL
                    else:
                        tail = tails[r]
                        if type(tail) is not str:
                            return None
                        text = PyUnicode_AsUTF8AndSize(tail, cython.address(tlen))
                if size + tlen + 4 > cap:
                    cap = 2 * cap + tlen + 4
                    grown = cython.cast(cython.p_char, PyMem_Realloc(buf, cap))
                    if grown == cython.NULL:
                        PyMem_Free(owned)
                        raise MemoryError()
                    buf = grown
                for i in range(tlen):
                    buf[size + i] = text[i]
                size += tlen
                PyMem_Free(owned)
                if j <= m:
                    buf[size] = 44  # ,
                    size += 1
                elif j == m + 2:
                    buf[size] = 13  # CR LF
                    buf[size + 1] = 10
                    size += 2
        return PyUnicode_DecodeUTF8(buf, size, cython.NULL)
    finally:
        PyMem_Free(buf)


@cython.cfunc
def _csv_c(rows: list) -> object:
    n: cython.Py_ssize_t = len(rows)
    cap: cython.Py_ssize_t = 256 * (n + 1)
    size: cython.Py_ssize_t = 0
    buf: cython.p_char = cython.cast(cython.p_char, PyMem_Malloc(cap))
    if buf == cython.NULL:
        raise MemoryError()
    r: cython.Py_ssize_t
    j: cython.Py_ssize_t
    i: cython.Py_ssize_t
    m: cython.Py_ssize_t
    tlen: cython.Py_ssize_t = 0
    text: cython.p_const_char
    owned: cython.p_char
    grown: cython.p_char
    try:
        for r in range(n):
            row = rows[r]
            if type(row) is not tuple or len(row) < 1:
                return None
            m = len(row)
            for j in range(m):
                v = row[j]
                owned = cython.NULL
                if j < m - 1:
                    if not isinstance(v, float):
                        return None
                    owned = PyOS_double_to_string(cython.cast(cython.double, v), 103, 9, 0,
                                                  cython.NULL)  # 103: 'g'
                    text = owned
                    tlen = 0
                    while text[tlen] != 0:
                        tlen += 1
                else:
                    if type(v) is not str:
                        return None
                    text = PyUnicode_AsUTF8AndSize(v, cython.address(tlen))
                    for i in range(tlen):
                        if text[i] == 44 or text[i] == 34 or text[i] == 13 or text[i] == 10:
                            return None  # , " CR LF: csv quotes the field
                    if tlen == 0 and m == 1:
                        return None  # csv writes "" for a lone empty field
                if size + tlen + 4 > cap:
                    cap = 2 * cap + tlen + 4
                    grown = cython.cast(cython.p_char, PyMem_Realloc(buf, cap))
                    if grown == cython.NULL:
                        PyMem_Free(owned)
                        raise MemoryError()
                    buf = grown
                for i in range(tlen):
                    buf[size + i] = text[i]
                size += tlen
                PyMem_Free(owned)
                if j < m - 1:
                    buf[size] = 44  # ,
                    size += 1
                else:
                    buf[size] = 13  # CR LF
                    buf[size + 1] = 10
                    size += 2
        return PyUnicode_DecodeUTF8(buf, size, cython.NULL)
    finally:
        PyMem_Free(buf)
