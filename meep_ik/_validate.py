"""The one place that checks user input before a kernel runs.

Every check raises ``TypeError`` (wrong kind or dtype) or ``ValueError`` (wrong shape,
layout, writability, aliasing, value) naming the argument and saying how to fix it.  Public
functions run all their checks before writing to any buffer, so a rejected call leaves every
caller-owned array exactly as it was.
"""
import math
import numbers

import numpy as np

_FIX = "use np.ascontiguousarray(x, dtype=np.{dt})"
_DTYPES = {t: np.dtype(t) for t in (np.float32, np.float64, np.int32, np.int64, np.uint8, np.bool_)}


def _shape_str(shape):
    """``(None, 3)`` -> ``"(*, 3)"``: ``*`` is any size."""
    parts = [str(s) if s is not None else "*" for s in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def array(name, a, shape, dtype=np.float32, writable=False):
    """Check that ``a`` is a C-contiguous ndarray of ``dtype`` whose shape matches ``shape``.

    ``shape`` is a tuple of ints and ``None`` (any size).  ``writable=True`` also demands a
    writable buffer (outputs and in-place arguments).  Returns ``a`` unchanged: never a copy,
    since a hidden copy would silently lose the solver's writes.
    """
    # Fast path first (this runs on every per-frame call); messages are built only on failure.
    dt = _DTYPES.get(dtype) or np.dtype(dtype)
    if type(a) is np.ndarray and a.dtype is dt and a.ndim == len(shape):
        fl = a.flags
        if fl.c_contiguous and (fl.writeable or not writable):
            if None not in shape:
                if a.shape == shape:
                    return a
            else:
                for s, t in zip(shape, a.shape):
                    if s is not None and s != t:
                        break
                else:
                    return a
    want = f"{dt.name} C-contiguous {_shape_str(shape)}"
    if not isinstance(a, np.ndarray):
        raise TypeError(
            f"{name}: expected a numpy array, {want}, got {type(a).__name__}; "
            + _FIX.format(dt=dt.name)
        )
    if a.dtype != dt:
        raise TypeError(f"{name}: expected {want}, got {a.dtype}; " + _FIX.format(dt=dt.name))
    if a.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, a.shape)):
        raise ValueError(f"{name}: expected shape {_shape_str(shape)}, got {a.shape}")
    if not a.flags.c_contiguous:
        raise ValueError(
            f"{name}: expected a C-contiguous array, got a strided view; "
            + _FIX.format(dt=dt.name)
            + (" and copy the result back" if writable else "")
        )
    if writable and not a.flags.writeable:
        raise ValueError(f"{name}: the solver writes into this array but it is read-only; pass a writable copy (x.copy())")
    return a  # an ndarray subclass (e.g. np.memmap) that passes every check


def point_pair(name_a, a, name_b, b):
    """Two (n, 3) point/ray arrays of one float dtype: float64 when ``a`` is float64, else
    float32 (anything else is then reported as not float32).  Returns (dtype, n)."""
    dt = a.dtype if isinstance(a, np.ndarray) and a.dtype in (np.float32, np.float64) else np.float32
    array(name_a, a, (None, 3), dt)
    array(name_b, b, (None, 3), dt)
    return dt, same_len([(name_a, a), (name_b, b)])


def same_len(names_arrays, axis=0):
    """All arrays must agree on ``shape[axis]``; returns that length."""
    items = list(names_arrays)
    n0 = items[0][1].shape[axis]
    for name, a in items[1:]:
        if a.shape[axis] != n0:
            raise ValueError(
                f"{name}: has {a.shape[axis]} rows but {items[0][0]} has {n0}; pass one row per item"
            )
    return n0


def no_alias(outputs, inputs):
    """No output buffer may share memory with any other argument.

    ``outputs`` and ``inputs`` are iterables of (name, array); ``None`` entries are skipped.
    """
    # the per-frame common case first, in plain loops (~0.5 us): distinct arrays that all
    # own their memory cannot overlap
    owned = set()
    for _, a in outputs:
        if a is not None:
            if a.base is not None or id(a) in owned:
                break
            owned.add(id(a))
    else:
        for _, a in inputs:
            if a is not None and (a.base is not None or id(a) in owned):
                break
        else:
            return
    outs = [(n, a) for n, a in outputs if a is not None]
    ins = [(n, a) for n, a in inputs if a is not None]
    for i, (no, ao) in enumerate(outs):
        for ni, ai in outs[i + 1:] + ins:
            # two distinct arrays that own their memory cannot overlap (the per-frame common
            # case, checked without a numpy call); otherwise bounds first, exact test last
            if ao is not ai and ao.base is None and ai.base is None:
                continue
            if np.may_share_memory(ao, ai) and np.shares_memory(ao, ai):
                raise ValueError(
                    f"{no}: shares memory with {ni}; the solver writes {no} while reading {ni}, pass separate arrays"
                )


def finite(name, a):
    """Reject NaN/inf in an input array (kernels guarantee finite-in, finite-out only)."""
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    return a


def non_negative(name, a):
    if (a < 0).any():
        raise ValueError(f"{name}: contains negative values; bone lengths must be >= 0")
    return a


_INT_MAX = 2**31 - 1  # kernels take counts as machine integers


def integer(name, v, minimum=None):
    if type(v) is int and (minimum is None or v >= minimum) and v <= _INT_MAX:
        return v
    if isinstance(v, bool) or not isinstance(v, (numbers.Integral, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
    if minimum is not None and v < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {v}")
    if v > _INT_MAX:
        raise ValueError(f"{name}: expected an int <= {_INT_MAX}, got {v}")
    return int(v)


def flag(name, v):
    """A bool (``np.bool_``, or the ints 0 / 1, too); TypeError naming ``name`` otherwise (a
    truth value taken of anything let ``parallel="no"`` run in parallel; review)."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (numbers.Integral, np.integer)) and v in (0, 1):
        return bool(v)
    raise TypeError(f"{name}: expected a bool (True / False), got {v!r}")


def real(name, v, minimum=None, maximum=None):
    t = type(v)
    if (t is float or t is int) and math.isfinite(v) and (minimum is None or v >= minimum) and (
        maximum is None or v <= maximum
    ):
        return float(v)
    if isinstance(v, bool) or not isinstance(v, (numbers.Real, np.floating, np.integer)):
        raise TypeError(f"{name}: expected a number, got {type(v).__name__}")
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"{name}: expected a finite number, got {v}")
    if minimum is not None and v < minimum:
        raise ValueError(f"{name}: expected a number >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name}: expected a number <= {maximum}, got {v}")
    return v
