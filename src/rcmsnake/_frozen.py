"""Immutable parameter objects: fixtures, tasks, the coupled robot and the controller.

The compiled control step (``rcmsnake.control.compiled``) copies a controller's parameters
into C buffers once, and states cache their fixtures' margins. Both are only sound if a
parameter cannot change behind them, so every public attribute of these objects is fixed
once the constructor returns: assigning one raises :class:`~rcmsnake.errors.ImmutableError`
naming the documented way instead. A change is a new value (:meth:`Frozen.replace`),
handed to a controller by :meth:`Controller.update`, which re-packs its step.

Attributes whose name starts with ``_`` stay the object's own business (caches such as
:class:`JointVelocityLimits`'s box, :class:`PostureTask`'s per-tick target).
"""

from __future__ import annotations

import inspect
from abc import ABCMeta
from typing import Any

import numpy as np

from .errors import ImmutableError, InputError

__all__ = ["Frozen", "FrozenMeta"]


class FrozenMeta(ABCMeta):
    """Freezes an instance once its (outermost) constructor returns, and keeps the
    constructor's arguments for :meth:`Frozen.replace`."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        obj = super().__call__(*args, **kwargs)
        # A copy of the caller's arrays: a later change of theirs must not reach replace().
        args = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
        kwargs = {k: v.copy() if isinstance(v, np.ndarray) else v for k, v in kwargs.items()}
        object.__setattr__(obj, "_init_args", (args, kwargs))
        object.__setattr__(obj, "_frozen", True)
        return obj


class Frozen(metaclass=FrozenMeta):
    """Mixin: public attributes are fixed after construction (see the module docstring)."""

    #: Public attributes that stay assignable (each documented where it is defined).
    _assignable: frozenset[str] = frozenset()
    #: The documented way to change a parameter, named in the error.
    _how_to_change = "make a new value with .replace(...)"

    def __setattr__(self, name: str, value: object) -> None:
        if (name[0] != "_" and name not in self._assignable
                and self.__dict__.get("_frozen", False)):
            raise ImmutableError(
                f"{type(self).__name__}.{name} cannot be assigned: {type(self).__name__} "
                f"is an immutable value; {self._how_to_change}")
        object.__setattr__(self, name, value)

    def __delattr__(self, name: str) -> None:
        if name[0] != "_" and self.__dict__.get("_frozen", False):
            raise ImmutableError(f"{type(self).__name__}.{name} cannot be deleted")
        object.__delattr__(self, name)

    def replace(self, **changes: object) -> Any:
        """A new object like this one with the constructor arguments in ``changes``
        replaced, validated as the constructor validates them (e.g.
        ``rcm.replace(radius=4e-3)``, ``limits.replace(q_max=...)``)."""
        args, kwargs = self.__dict__.get("_init_args", ((), {}))
        signature = inspect.signature(type(self).__init__)  # (self, ...)
        bound = signature.bind(None, *args, **kwargs)
        names = list(signature.parameters)[1:]
        unknown = [k for k in changes if k not in names]
        if unknown:
            raise InputError(
                f"{type(self).__name__}.replace: no parameter {', '.join(map(repr, unknown))}; "
                f"it takes {', '.join(names)}")
        bound.arguments.update(changes)
        return type(self)(*bound.args[1:], **bound.kwargs)
