"""What :mod:`rcmsnake.control.kernel` needs of Cython's ``cython`` module when Cython is
not installed: the kernel then runs as plain Python (the same source, slower).

Only the names the kernel uses: the decorators are no-ops, the C types are Python's.
"""

from __future__ import annotations

compiled = False


def _identity(obj=None, *args, **kwargs):
    if callable(obj) and not args and not kwargs:
        return obj
    return _identity


cclass = ccall = cfunc = inline = final = locals = exceptval = boundscheck = wraparound = _identity
initializedcheck = cdivision = nogil = _identity


def cast(kind, value, *args, **kwargs):
    return value


def declare(kind=None, value=None, **kwargs):
    return value


class _Type:
    def __getitem__(self, item):
        return self

    def __call__(self, value=0):
        return value


double = int = longlong = bint = Py_ssize_t = p_double = _Type()
