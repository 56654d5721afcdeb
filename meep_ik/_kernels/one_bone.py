"""njit kernels for one-bone surface alignment (1BSA) and the terrain contact step.

Alignment, per bone (all float32, branch-free so the batch loops vectorise):

* ``a`` = the bone-local ``axis`` turned into world space, ``n`` = the contact normal (neither
  needs unit length).
* The half angle ``theta / 2`` by half-angle formulas, accurate at every angle from 0 to 180
  degrees (no ``acos`` of a rounded dot product, no cancellation near 180): with
  ``y = |a x n|``, ``x = a . n``, ``m = |a| |n|``, ``theta / 2 = atan(y / (m + x))`` for
  ``x >= 0`` and ``pi/2 - atan(y / (m - x))`` for ``x < 0`` (see ``_arc_angle``).  Rotation
  axis ``a x n`` made exactly perpendicular to ``a``, or, for (near) opposite vectors,
  ``e x a`` with ``e`` the world axis least aligned with ``a`` (the rule of
  ``quat.v_any_perpendicular``).  That is the shortest arc: no twist about the normal.
* Clamp and blend: ``g = w * min(theta / 2, limit / 2)`` with ``w = strength * influence``
  in [0, 1]; ``delta = (u sin g, cos g)`` is exactly ``slerp(identity, clamped arc, w)`` (the
  ``w``-th power of the arc's quaternion), so ``delta * q`` is ``slerp(q, aligned, w)`` on
  the shortest path (``dot(q, delta * q) = cos g >= 0``), renormalised to first order.
* No libm call (numba has no vector libm here; a call keeps a loop scalar): ``atan`` on
  ``|z| <= tan(pi/8)`` (after ``atan(r) = pi/4 + atan((r-1)/(r+1))``), ``sin`` and ``cos`` on
  [0, pi/2] are float32 minimax polynomials of degree 11, 9 and 10 (errors 2e-8, 9e-8, 9e-8:
  float32 rounding; ``test_polynomials_match_the_exact_functions``; the whole clamped slerp
  agrees with the float64 formula to 2e-7 over 0..pi and w in 0..1).  One sqrt for
  ``|a| |n|``, one for ``|a x n|``, one division (shared by the atan argument and the axis
  normalisation), none in the renormalisation.  Products and sums go through ``fma``
  (``llvm.fma``: one rounding, the same bits in scalar and SIMD code, unlike fastmath).
* Exact-arc path: a bone at full weight whose arc is clearly within its limit (the common
  case: a foot in contact at strength 1) needs no angle at all; its delta is the arc itself,
  ``(a x n, m + x)`` normalised (written without cancellation near 180 degrees, see
  ``_fast_arc``): one sqrt, one division, no polynomials.  It agrees with the angle path to
  float32 rounding, and which path a bone takes depends on that bone's values alone
  (``_fast_ok``), so a batch still equals its single-bone calls bit for bit.  A block that
  mixes both kinds of active bone runs both paths and keeps each bone's own result.
* A shared coordinate axis ``c e_k`` (a compile-time variant) is solved in the bone's own
  frame instead: ``n`` turned into it, the arc from ``sign(c) e_k`` to it, applied on the
  right of the rotation (``_local_arc_x``): the same shortest arc, fewer operations.

A weight <= 0 (or NaN), a zero normal or axis, any NaN / inf in the bone's rotation, axis,
normal or parent, or vectors too long for float32 products (``_arc_axis``) leave the bone's
quaternion bit-for-bit unchanged (finite in, finite out).

The batch kernel (``align_range``) runs short loops per block of ``BLOCK`` bones, joined by a
struct-of-arrays scratch buffer that stays in L1 (see there): one loop with all the math is
one dependency chain per bone longer than the CPU's reorder window (measured 7 ns per bone,
latency-bound); split, 3.1 ns with 256-bit and 2.5 ns with 512-bit vectors
(``prefer_512_bit_vectors``), ~2.0 ns with the exact-arc path and ~1.8-1.9 with the local
frame of a coordinate axis, 100,000 full-weight bones on one core of this project's Xeon
(a kernel that only reads those inputs and writes the output takes ~1.4-1.5 ns there: the
batch lives in L3).  Measured and not kept (A/B in one process): fusing the
exact arc into loop 1, into the last loop or one lag behind loop 1 (divider work next to
FP work: +1..9%; again with the local frame, the exact arc and product fused into one loop
for blocks that are all exact arcs: +2..12%), a reciprocal square root estimate
(``afn`` flags: ``vrsqrt14ps`` and a Newton step) for the exact arc's ``1 / sqrt`` (-2.5%,
and the scalar remainder loop would round differently from the vector one),
transposing rotations in and out with explicit 8-shuffle intrinsics (the same in cache, 18%
slower at 100k: the transposes no longer overlap the math's memory traffic), prefetching
the next block or its output lines (+15..40%), a sqrt-free reciprocal square root (no gain),
blocks of 64..512 bones (within noise), 256-bit vectors (+30%).  What keeps
those loops SIMD (each measured to fall back to scalar code, 4-10x slower, otherwise): flat
1-D indexing with unsigned indices (a signed ``b + i`` gets a negative-index fix-up that LLVM
cannot see through), every helper inlined (``jit_inline``) and given scalars, not arrays (an
array argument leaves reference-count calls in the loop, which keep it scalar: why loops
that read the same rows repeat their loads rather than share a helper), selects computed
into variables before an unconditional store (a ternary inside the store became masked
scatters), no int64 reduction in a float32 loop (halves the width), no loop that reads and
writes the same caller array (in place works because the last loop reads the rotations
from the buffer).
"""
import math

import numpy as np
from numba import prange, types
from numba.extending import overload

from ._jit import jit, jit_inline, jit_parallel
from ._llvm import flush_denormals, fma, prefer_512_bit_vectors, restore_fp_mode, select

F = np.float32
_ONE = F(1.0)
_TWO = F(2.0)
_HALF = F(0.5)
_ZERO = F(0.0)
_TINY = F(1e-30)
_BIG = F(1e30)
_F32_MIN = F(np.finfo(np.float32).tiny)   # smallest normal float32, ~1.18e-38
_LA_MAX = F(1e9)    # |a|^2 and |a|^2 |n|^2 bounds of an active bone (see ``_arc_axis``)
_LAL_MAX = F(1e18)
_MS_MIN = F(1e-12)  # |a|^3 |n| of an active bone (see ``_arc_axis``)
_INF = F(np.inf)
_TAN_PI8 = F(0.41421356237309503)
_PI4 = F(math.pi / 4)
_PI2 = F(math.pi / 2)
_PI = F(math.pi)
# unsigned indices: numba adds no negative-index wraparound for them, which keeps the
# addresses affine for LLVM (a signed ``b + i`` index leaves the loop scalar: "cannot
# identify array bounds")
U = np.uint64
_U1 = U(1)
_U2 = U(2)
_U3 = U(3)
_U4 = U(4)
# minimax polynomials (fitted in float64, rounded to float32; errors measured in float32
# by tests/test_one_bone.py::test_polynomials_match_the_exact_functions)
# atan(z) = z + z^3 P(z^2) on |z| <= tan(pi/8)
_AT0 = F(-0.3333333186439138)
_AT1 = F(0.19999559530746697)
_AT2 = F(-0.14264507754728056)
_AT3 = F(0.10748863399054369)
_AT4 = F(-0.06466848705108043)
# sin(g) = g + g^3 P(g^2), cos(g) = 1 + g^2 Q(g^2) on [0, pi/2]
_SN0 = F(-0.16666665969680725)
_SN1 = F(0.008333242549544121)
_SN2 = F(-0.0001982278399212101)
_SN3 = F(2.6348762965247568e-06)
_CS0 = F(-0.49999999965127306)
_CS1 = F(0.041666659442043605)
_CS2 = F(-0.0013888653024166984)
_CS3 = F(2.4774661101253063e-05)
_CS4 = F(-2.6299076711305347e-07)


# --------------------------------------------------------------------- argument picking
def pick(x, i):  # pragma: no cover - replaced by the overload in njit code
    """``x`` for a scalar (one value for every item), ``x[i]`` for a per-item array, as
    float32.  Also the two-bone batch's per-limb or single weight.  A scalar is a compiled
    variant, not a placeholder array: LLVM's runtime overlap check cannot tell a placeholder
    is never read (see ``two_bone``).  Inlined at numba IR level: a call left inside a large
    batch loop keeps it scalar."""
    raise NotImplementedError


@overload(pick, jit_options=dict(cache=True), inline="always")
def _pick_impl(x, i):
    if isinstance(x, types.Array):
        return lambda x, i: F(x[i])
    if isinstance(x, (types.Float, types.Integer)):
        return lambda x, i: F(x)
    return None


def pick3(a, af, j):  # pragma: no cover
    """The row of an (n, 3) array ``a`` that starts at flat index ``j`` (uint64, = 3 * row)
    of its flat view ``af``, or the single row of a (3,) array."""
    raise NotImplementedError


# inlined like every helper the batch loops call: left as a call, it kept the per-bone loop
# scalar in the process that compiled it (9.0 vs 2.8 ns per bone until a later process
# loaded the disk cache; tests/test_one_bone.py::test_kernel_overloads_used_in_loops_are_inlined)
@overload(pick3, jit_options=dict(cache=True), inline="always")
def _pick3_impl(a, af, j):
    if isinstance(a, types.Array) and a.ndim == 1:
        return lambda a, af, j: (af[0], af[1], af[2])
    if isinstance(a, types.Array) and a.ndim == 2:
        return lambda a, af, j: (af[j], af[j + _U1], af[j + _U2])
    return None


# --------------------------------------------------------------------- float32 math


@jit_inline
def _dot3(ax, ay, az, bx, by, bz):
    return fma(ax, bx, fma(ay, by, az * bz))


@jit_inline
def _cross(ax, ay, az, bx, by, bz):
    return (fma(ay, bz, -(az * by)), fma(az, bx, -(ax * bz)), fma(ax, by, -(ay * bx)))


@jit_inline
def _qmul(ax, ay, az, aw, bx, by, bz, bw):
    return (fma(aw, bx, fma(ax, bw, fma(ay, bz, -(az * by)))),
            fma(aw, by, fma(-ax, bz, fma(ay, bw, az * bx))),
            fma(aw, bz, fma(ax, by, fma(-ay, bx, az * bw))),
            fma(aw, bw, fma(-ax, bx, fma(-ay, by, -(az * bz)))))


@jit_inline
def _rotate(qx, qy, qz, qw, vx, vy, vz):
    """q v q* for a unit q: v + w t + q_v x t with t = q_v x 2v (``v + w t`` rides in the
    cross product's fma chain; ``2v`` is loop-invariant for a shared axis: 15 operations per
    bone instead of 18 there, 18 with per-bone axes)."""
    tx, ty, tz = _cross(qx, qy, qz, vx + vx, vy + vy, vz + vz)
    return (fma(qy, tz, fma(-qz, ty, fma(qw, tx, vx))),
            fma(qz, tx, fma(-qx, tz, fma(qw, ty, vy))),
            fma(qx, ty, fma(-qy, tx, fma(qw, tz, vz))))


# A shared axis along a coordinate axis, ``c e_k`` (the usual case: a bone's local up or
# forward axis), reaches ``align_range`` as a tuple with ``c`` at index k and None elsewhere
# (built inside the ``align_*_x/y/z`` entry points, see ``kernel_for``): a compile-time
# variant solved in the bone's own frame (see ``_local_arc_x`` below).  Its world axis, only
# needed for the rare opposite-vector fallback, is the rotation matrix's column k times c:
# ``_rotate``'s formula with v = c e_k and its exact zero terms dropped.
@jit_inline
def _axis_x(c, qx, qy, qz, qw):
    c2 = c + c
    y = qy * c2
    z = qz * c2
    return fma(-qy, y, fma(-qz, z, c)), fma(qx, y, qw * z), fma(qx, z, -(qw * y))


@jit_inline
def _axis_y(c, qx, qy, qz, qw):
    c2 = c + c
    x = qx * c2
    z = qz * c2
    return fma(qy, x, -(qw * z)), fma(-qz, z, fma(-qx, x, c)), fma(qy, z, qw * x)


@jit_inline
def _axis_z(c, qx, qy, qz, qw):
    c2 = c + c
    x = qx * c2
    y = qy * c2
    return fma(qz, x, qw * y), fma(qz, y, -(qw * x)), fma(-qx, x, fma(-qy, y, c))


def world_axis(axes, af, j, qx, qy, qz, qw):  # pragma: no cover
    """The bone-local axis (row at flat index ``j`` of ``axes``, see ``pick3``, or a
    coordinate-axis tuple, see ``_axis_x``) turned into world space by the unit quaternion q."""
    raise NotImplementedError


def _coordinate(axes):
    """k for a coordinate-axis tuple (a float at index k, None elsewhere), else None."""
    if not (isinstance(axes, types.BaseTuple) and len(axes) == 3):
        return None
    k = [i for i, t in enumerate(axes.types) if isinstance(t, types.Float)]
    rest = [t for t in axes.types if not isinstance(t, types.Float)]
    if len(k) != 1 or not all(isinstance(t, types.NoneType) for t in rest):
        return None
    return k[0]


@overload(world_axis, jit_options=dict(cache=True), inline="always")
def _world_axis_impl(axes, af, j, qx, qy, qz, qw):
    if isinstance(axes, types.Array):
        def impl(axes, af, j, qx, qy, qz, qw):
            vx, vy, vz = pick3(axes, af, j)
            return _rotate(qx, qy, qz, qw, vx, vy, vz)
        return impl
    k = _coordinate(axes)
    if k == 0:
        return lambda axes, af, j, qx, qy, qz, qw: _axis_x(axes[0], qx, qy, qz, qw)
    if k == 1:
        return lambda axes, af, j, qx, qy, qz, qw: _axis_y(axes[1], qx, qy, qz, qw)
    if k == 2:
        return lambda axes, af, j, qx, qy, qz, qw: _axis_z(axes[2], qx, qy, qz, qw)
    return None


# ------------------------------------------ the local frame of a shared coordinate axis
# With a shared axis ``c e_k`` (the tuples above) the arc is found in the bone's own frame:
# the normal turned into it, ``nl = conj(q) n q``, and the arc from ``sign(c) e_k`` to
# ``nl``, applied on the right: ``q * d_local`` is ``d_world * q`` for the same shortest arc
# (conjugation by q maps one onto the other).  ``e_k x nl`` has an exact zero at k, so the
# rotation axis is exactly perpendicular to the bone axis without the fix-up of
# ``_arc_axis``, the world axis, cross product and fix-up (~29 operations per bone) become
# one rotation of the normal (18), and the delta's zero at k makes its product with q 12
# operations instead of 16.  Measured (A/B, one process): -7..-10% per bone on batches that
# stay in L2, -3..-6% at 100,000 bones (there the L3 traffic sets most of the time).  Only
# the direction of ``c`` counts here, so its sign is all the kernels use.
_LQ_MAX = F(31622.777)  # |q|^2 of an active bone: the general path's |a|^2 < 1e9 for a unit axis


@jit_inline
def _local_normal(c, qx, qy, qz, qw, nx, ny, nz, w):
    """``(lx, ly, lz, ms, wa)``: ``sign(c) nl`` (see above), ``ms = |nl|`` and the weight
    ``wa`` (0 for an inactive bone: w == 0, a (near) zero normal, NaN / inf, ``|nl|^2 >=
    1e18`` or ``|q|^2 >= 31622.777``, i.e. a rotation of norm ~178 as on the general path)."""
    lx, ly, lz = _rotate(-qx, -qy, -qz, qw, nx, ny, nz)
    ln = _dot3(lx, ly, lz, lx, ly, lz)
    lq = fma(qx, qx, fma(qy, qy, fma(qz, qz, qw * qw)))
    active = (w > _ZERO) & (ln > F(1e-12)) & (ln < _LAL_MAX) & (lq < _LQ_MAX)
    s = select(c > _ZERO, _ONE, -_ONE)     # the arc from -e_k to nl is the arc from e_k to -nl
    return s * lx, s * ly, s * lz, math.sqrt(ln), select(active, w, _ZERO)


# ``_arc_axis``'s outputs in the local frame, ``(cx, cy, cz, xs, ms, wa)`` with
# ``c = e_k x nl`` (its zero at k a literal, dropped by ``store3``), ``xs = e_k . nl``
@jit_inline
def _local_arc_x(c, qx, qy, qz, qw, nx, ny, nz, w):
    lx, ly, lz, ms, wa = _local_normal(c, qx, qy, qz, qw, nx, ny, nz, w)
    return _ZERO, -lz, ly, lx, ms, wa


@jit_inline
def _local_arc_y(c, qx, qy, qz, qw, nx, ny, nz, w):
    lx, ly, lz, ms, wa = _local_normal(c, qx, qy, qz, qw, nx, ny, nz, w)
    return lz, _ZERO, -lx, ly, ms, wa


@jit_inline
def _local_arc_z(c, qx, qy, qz, qw, nx, ny, nz, w):
    lx, ly, lz, ms, wa = _local_normal(c, qx, qy, qz, qw, nx, ny, nz, w)
    return -ly, lx, _ZERO, lz, ms, wa


# ``q * d`` for a delta whose component x, y or z is zero (``_qmul(q, d)`` with those terms
# dropped)
@jit_inline
def _qmul_d0x(qx, qy, qz, qw, dx, dy, dz, dw):
    return (fma(qx, dw, fma(qy, dz, -(qz * dy))),
            fma(qw, dy, fma(-qx, dz, qy * dw)),
            fma(qw, dz, fma(qx, dy, qz * dw)),
            fma(qw, dw, fma(-qy, dy, -(qz * dz))))


@jit_inline
def _qmul_d0y(qx, qy, qz, qw, dx, dy, dz, dw):
    return (fma(qw, dx, fma(qx, dw, qy * dz)),
            fma(-qx, dz, fma(qy, dw, qz * dx)),
            fma(qw, dz, fma(-qy, dx, qz * dw)),
            fma(qw, dw, fma(-qx, dx, -(qz * dz))))


@jit_inline
def _qmul_d0z(qx, qy, qz, qw, dx, dy, dz, dw):
    return (fma(qw, dx, fma(qx, dw, -(qz * dy))),
            fma(qw, dy, fma(qy, dw, qz * dx)),
            fma(qx, dy, fma(-qy, dx, qz * dw)),
            fma(qw, dw, fma(-qx, dx, -(qy * dy))))


def arc_start(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):  # pragma: no cover
    """``_arc_axis``'s outputs for the bone at flat index ``j3``: in world space for axis
    arrays, in the bone's frame for a coordinate-axis tuple (see above)."""
    raise NotImplementedError


@overload(arc_start, jit_options=dict(cache=True), inline="always")
def _arc_start_impl(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):
    if isinstance(axes, types.Array):
        def impl(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):
            ax, ay, az = world_axis(axes, af, j3, qx, qy, qz, qw)
            return _arc_axis(ax, ay, az, nx, ny, nz, w)
        return impl
    k = _coordinate(axes)
    if k == 0:
        return lambda axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w: _local_arc_x(
            axes[0], qx, qy, qz, qw, nx, ny, nz, w)
    if k == 1:
        return lambda axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w: _local_arc_y(
            axes[1], qx, qy, qz, qw, nx, ny, nz, w)
    if k == 2:
        return lambda axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w: _local_arc_z(
            axes[2], qx, qy, qz, qw, nx, ny, nz, w)
    return None


def fallback_arc(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):  # pragma: no cover
    """``(px, py, pz, xs, ms)`` for a (near) opposite bone: the half turn's axis
    ``_perpendicular(world axis)`` (in the bone's frame for a coordinate-axis tuple, its
    zero at k exact) and ``xs``, ``ms`` of ``arc_start``."""
    raise NotImplementedError


@overload(fallback_arc, jit_options=dict(cache=True), inline="always")
def _fallback_arc_impl(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):
    if isinstance(axes, types.Array):
        def impl(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):
            _, _, _, xs, ms, _ = arc_start(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w)
            ax, ay, az = world_axis(axes, af, j3, qx, qy, qz, qw)
            px, py, pz = _perpendicular(ax, ay, az)
            return px, py, pz, xs, ms
        return impl
    k = _coordinate(axes)
    if k is None:
        return None

    def impl(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w):
        _, _, _, xs, ms, _ = arc_start(axes, af, j3, qx, qy, qz, qw, nx, ny, nz, w)
        ax, ay, az = world_axis(axes, af, j3, qx, qy, qz, qw)
        px, py, pz = _perpendicular(ax, ay, az)
        # in the bone's frame, where p's component k is zero up to rounding (p is
        # perpendicular to the axis): dropped, so exactly zero
        lx, ly, lz = _rotate(-qx, -qy, -qz, qw, px, py, pz)
        return (select(k == 0, _ZERO, lx), select(k == 1, _ZERO, ly),
                select(k == 2, _ZERO, lz), xs, ms)
    return impl


def store3(axes, buf, r0, r1, r2, i, x, y, z):  # pragma: no cover
    """``buf[r0 + i], buf[r1 + i], buf[r2 + i] = x, y, z``, skipping component k (always
    zero) for a coordinate-axis tuple."""
    raise NotImplementedError


@overload(store3, jit_options=dict(cache=True), inline="always")
def _store3_impl(axes, buf, r0, r1, r2, i, x, y, z):
    k = None if isinstance(axes, types.Array) else _coordinate(axes)
    if k == 0:
        def impl(axes, buf, r0, r1, r2, i, x, y, z):
            buf[r1 + i] = y
            buf[r2 + i] = z
    elif k == 1:
        def impl(axes, buf, r0, r1, r2, i, x, y, z):
            buf[r0 + i] = x
            buf[r2 + i] = z
    elif k == 2:
        def impl(axes, buf, r0, r1, r2, i, x, y, z):
            buf[r0 + i] = x
            buf[r1 + i] = y
    else:
        def impl(axes, buf, r0, r1, r2, i, x, y, z):
            buf[r0 + i] = x
            buf[r1 + i] = y
            buf[r2 + i] = z
    return impl


def load3(axes, buf, r0, r1, r2, i):  # pragma: no cover
    """``(buf[r0 + i], buf[r1 + i], buf[r2 + i])``, a literal zero at k for a coordinate-axis
    tuple (see ``store3``)."""
    raise NotImplementedError


@overload(load3, jit_options=dict(cache=True), inline="always")
def _load3_impl(axes, buf, r0, r1, r2, i):
    k = None if isinstance(axes, types.Array) else _coordinate(axes)
    if k == 0:
        return lambda axes, buf, r0, r1, r2, i: (_ZERO, buf[r1 + i], buf[r2 + i])
    if k == 1:
        return lambda axes, buf, r0, r1, r2, i: (buf[r0 + i], _ZERO, buf[r2 + i])
    if k == 2:
        return lambda axes, buf, r0, r1, r2, i: (buf[r0 + i], buf[r1 + i], _ZERO)
    return lambda axes, buf, r0, r1, r2, i: (buf[r0 + i], buf[r1 + i], buf[r2 + i])


def sq3(axes, x, y, z):  # pragma: no cover
    """``x^2 + y^2 + z^2`` (``_dot3``), without the zero component of a coordinate-axis tuple
    (``fma(0, 0, v)`` is not folded: it would turn a -0 into +0)."""
    raise NotImplementedError


@overload(sq3, jit_options=dict(cache=True), inline="always")
def _sq3_impl(axes, x, y, z):
    k = None if isinstance(axes, types.Array) else _coordinate(axes)
    if k == 0:
        return lambda axes, x, y, z: fma(y, y, z * z)
    if k == 1:
        return lambda axes, x, y, z: fma(x, x, z * z)
    if k == 2:
        return lambda axes, x, y, z: fma(x, x, y * y)
    return lambda axes, x, y, z: _dot3(x, y, z, x, y, z)


def apply_delta(axes, dx, dy, dz, dw, qx, qy, qz, qw):  # pragma: no cover
    """The rotation turned by the delta: ``d * q`` (a world-space delta), or ``q * d`` (a
    delta in the bone's frame, its component k zero) for a coordinate-axis tuple."""
    raise NotImplementedError


@overload(apply_delta, jit_options=dict(cache=True), inline="always")
def _apply_delta_impl(axes, dx, dy, dz, dw, qx, qy, qz, qw):
    k = None if isinstance(axes, types.Array) else _coordinate(axes)
    if k is None:
        return lambda axes, dx, dy, dz, dw, qx, qy, qz, qw: _qmul(dx, dy, dz, dw,
                                                                  qx, qy, qz, qw)
    f = (_qmul_d0x, _qmul_d0y, _qmul_d0z)[k]
    return lambda axes, dx, dy, dz, dw, qx, qy, qz, qw: f(qx, qy, qz, qw, dx, dy, dz, dw)


@jit_inline
def _clamp_w(w):
    return min(select(w > _ZERO, w, _ZERO), _ONE)       # NaN -> 0


@jit_inline
def _half_limit(lim):
    return _HALF * min(select(lim > _ZERO, lim, _ZERO), _PI)


@jit_inline
def _arc_axis(ax, ay, az, nx, ny, nz, w):
    """Step 1 of the shortest arc turning a toward n (neither needs unit length).

    Returns ``(cx, cy, cz, xs, ms, wa)``: the rotation axis ``a x n`` made exactly
    perpendicular to ``a`` and scaled by ``|a|^2``, ``xs = (a . n) |a|^2`` and
    ``ms = |a| |n| |a|^2`` (the same scale; ``_nondegenerate`` then tells (near) opposite
    vectors), and the weight ``wa`` (0 for an inactive bone: w == 0, a zero vector (squared
    length <= 1e-12, or ``|a|^3 |n| <= 1e-12``), NaN / inf anywhere, or
    vectors so long that the products below would overflow float32: ``|a|^2 >= 1e9``, i.e.
    a rotation of norm ~178 or more, or ``|a|^2 |n|^2 >= 1e18``).
    """
    la = _dot3(ax, ay, az, ax, ay, az)
    ln = _dot3(nx, ny, nz, nx, ny, nz)
    cx, cy, cz = _cross(ax, ay, az, nx, ny, nz)
    d = _dot3(ax, ay, az, nx, ny, nz)
    lal = la * ln
    ms = la * math.sqrt(lal)
    # |c'|^2 (below) reaches |a|^6 |n|^2 = la^2 lal: bounded by 1e36 (NaN fails every test);
    # and it falls to ms^2 sin^2: ms > 1e-12 keeps the products the angle needs normal
    # float32 numbers (below, vectors of length 1e-5 had their angles distorted)
    active = ((w > _ZERO) & (la > F(1e-12)) & (ln > F(1e-12))
              & (la < _LA_MAX) & (lal < _LAL_MAX) & (ms > _MS_MIN))
    # make the axis exactly perpendicular to a: near 180 degrees a x n is tiny and its
    # rounding tilts it toward a, and a half turn about a tilted axis misses by twice the
    # tilt (measured 0.1 rad at 180 - 1e-5 degrees without this)
    ca = _dot3(cx, cy, cz, ax, ay, az)
    cx = fma(cx, la, -(ca * ax))
    cy = fma(cy, la, -(ca * ay))
    cz = fma(cz, la, -(ca * az))
    wa = select(active, w, _ZERO)
    return cx, cy, cz, d * la, ms, wa


@jit_inline
def _nondegenerate(cc, ms, xs):
    """1 for an ordinary arc, 0 for (near) opposite vectors (``|a x n|^2 <= 1e-13 |a|^2
    |n|^2`` and ``a . n < 0``, from ``cc = |c|^2``, ``ms`` and ``xs`` of ``_arc_axis``, all
    scaled by powers of ``|a|^2``, or of the local frame's ``arc_start``): then the axis is
    ``_perpendicular(a)``.  That is within ~3e-7 rad of opposite: float32 unit vectors carry
    ~1e-7 of direction error, more once turned by a quaternion, so vectors opposite up to
    rounding get the documented half turn, not an axis made of rounding noise (with 1e-14,
    0.01-0.3% of 20,000 such bones missed it on the general path, 6.5% on the local frame's;
    ``test_opposite_up_to_rounding_turns_about_the_rule_axis``).  (Near) parallel
    vectors need no fallback: both paths turn them by ~0 about whatever ``c`` is, and
    ``c = 0`` gives exactly no turn.  Tested where ``|c|^2`` is needed anyway (the angle
    path), not in the first loop: ~3% of a batch; the exact arc needs no test (see
    ``_fast_ok``)."""
    return select((cc <= F(1e-13) * (ms * ms)) & (xs < _ZERO), _ZERO, _ONE)


@jit_inline
def _perpendicular(ax, ay, az):
    """``e x a``, ``e`` the world axis least aligned with ``a`` (the rule of
    ``quat.v_any_perpendicular``): the axis of the half turn between opposite vectors.
    Exactly perpendicular to ``a`` (its components are ``a``'s, swapped)."""
    bx = abs(ax)
    by = abs(ay)
    bz = abs(az)
    use_x = (bx <= by) & (bx <= bz)
    use_y = by <= bz              # only consulted when not use_x
    px = select(use_x, _ZERO, select(use_y, az, -ay))
    py = select(use_x, -az, select(use_y, _ZERO, ax))
    pz = select(use_x, ay, select(use_y, -ax, _ZERO))
    return px, py, pz


@jit_inline
def _arc_angle(cx, cy, cz, cc, xs, ms, ym):
    """Step 2: ``(ux, uy, uz, z, b2, s2)``, the unit axis and the half angle of the arc as
    ``theta / 2 = b2 + s2 * atan(z)`` with ``|z| <= tan(pi/8)`` (``cc = |c|^2``; ``ym`` from
    ``_nondegenerate``, 0 with the fallback axis).

    Half-angle formulas, free of cancellation at every angle: with ``y = |a x n|``,
    ``x = a . n``, ``m = |a| |n|`` (all times ``|a|^2``), ``tan(theta/2) = y / (m + x)`` for
    ``x >= 0`` and ``cot(theta/2) = y / (m - x)`` for ``x < 0``: so ``r = y / (m + |x|)`` in
    [0, 1] and ``theta/2 = atan(r)`` or ``pi/2 - atan(r)``; then ``atan(r) = pi/4 +
    atan((r - 1) / (r + 1))`` for ``r > tan(pi/8)``.  One sqrt and one division (shared by
    ``z`` and ``1 / |axis|``).
    """
    L = math.sqrt(cc)                             # |a x n| * |a|^2 (or the fallback's length)
    y = L * ym                                    # 0 for (near) opposite
    den = ms + abs(xs)                            # (m + |x|) * |a|^2
    big = y > _TAN_PI8 * den
    num = select(big, y - den, y)
    dd = select(big, y + den, den)
    # the one division, guarded at float32's smallest normal number (not 1e-30: down to it
    # the quotient is exact, and an active bone's dd L stays above it unless the arc is ~0)
    inv = _ONE / max(dd * L, _F32_MIN)
    z = num * L * inv                             # atan argument, |z| <= tan(pi/8)
    # 1 / |axis|, capped: with L = 0 (a zero axis: exactly aligned vectors) it would be
    # dd / 1.2e-38, inf for dd > ~4, and 0 * inf = NaN components (the cap keeps them 0)
    inv_l = min(dd * inv, _BIG)
    at0 = select(big, _PI4, _ZERO)
    neg = xs < _ZERO
    b2 = select(neg, _PI2 - at0, at0)
    s2 = select(neg, -_ONE, _ONE)
    return cx * inv_l, cy * inv_l, cz * inv_l, z, b2, s2


@jit_inline
def _atan_small(z):
    """atan(z) for |z| <= tan(pi/8): z + z^3 P(z^2), P minimax of degree 4 (fit error 1e-9;
    2e-8 evaluated in float32, below float32 rounding of the result)."""
    z2 = z * z
    p = fma(_AT4, z2, _AT3)
    p = fma(p, z2, _AT2)
    p = fma(p, z2, _AT1)
    p = fma(p, z2, _AT0)
    return fma(z * z2, p, z)


@jit_inline
def _sincos(g):
    """(sin g, cos g) for g in [0, pi/2]: minimax polynomials (sin: g + g^3 P3(g^2), fit
    error 3e-8; cos: 1 + g^2 P4(g^2), fit error 1e-9; 9e-8 each evaluated in float32, i.e.
    float32 rounding; sin^2 + cos^2 - 1 within 2e-7, removed by the renormalisation)."""
    g2 = g * g
    s = fma(_SN3, g2, _SN2)
    s = fma(s, g2, _SN1)
    s = fma(s, g2, _SN0)
    c = fma(_CS4, g2, _CS3)
    c = fma(c, g2, _CS2)
    c = fma(c, g2, _CS1)
    c = fma(c, g2, _CS0)
    return fma(g * g2, s, g), fma(g2, c, _ONE)


@jit_inline
def _arc_sincos(z, b2, s2, wa, hl):
    """Step 3: ``(sin g, cos g)``, ``g = wa * min(theta / 2, hl)``: the half angle of the
    clamped arc (``hl`` = limit / 2) slerped from identity by ``wa``; the delta rotation is
    ``(u sin g, cos g)``."""
    h = fma(s2, _atan_small(z), b2)               # theta / 2 in [0, pi/2]
    return _sincos(wa * min(h, hl))


# The exact-arc path.  A full-weight bone whose arc is within its limit needs no angle: its
# delta is the arc itself, (a x n, |a||n| + a . n) normalised, which is algebraic.  Skipping
# the atan / half-angle / sin / cos polynomials saves ~10% of a full-weight batch (the
# common case: a foot in contact at strength 1).  Both paths give the same rotation to
# float32 rounding (2e-7); which one a bone takes depends on its own values only, so a batch
# still equals the loop of single-bone calls bit for bit.
_FAST_COS_MARGIN = F(2e-6)  # only arcs clearly inside the limit (the rest are clamped)
_FAST_MS_MIN = F(1e-4)      # |a| |n| |a|^2 range where the products below stay normal
_FAST_MS_MAX = F(1e9)       # float32 numbers (smaller or larger vectors: the angle path)


@jit_inline
def _limit_cos(lim):
    """cos(limit) (limit clamped to [0, pi]) plus a margin, float32 polynomial
    (``1 - 2 sin^2(limit / 2)``): the threshold of ``_fast_ok``.  The same function for a
    scalar and a per-bone limit, so both give the same bits."""
    s, _ = _sincos(_half_limit(lim))
    return fma(-_TWO * s, s, _ONE) + _FAST_COS_MARGIN


@jit_inline
def _fast_ok(wa, xs, ms, cl):
    """Whether a bone takes the exact-arc path: full weight, vectors in the range of
    ``_FAST_MS_*``, and an arc within the limit (``a . n >= |a| |n| cos(limit)``, cos with
    the margin).

    That excludes every (near) opposite bone (``_nondegenerate`` 0) without testing it:
    ``cl >= -1 + 1.5e-6`` for any limit, so a bone that passes has ``cos(theta) >= -1 + 1e-6``
    after float32 rounding, ``|a x n|^2 >= 2e-6 |a|^2 |n|^2``, far above the ``1e-13`` of
    ``_nondegenerate`` (``test_exact_arc_path_never_takes_opposite_bones``).  Not testing it
    saves ~4 of the exact-arc loop's ~26 vector operations per 16 bones."""
    return (wa >= _ONE) & (ms >= _FAST_MS_MIN) & (ms <= _FAST_MS_MAX) & (xs >= ms * cl)


@jit_inline
def _fast_arc(cx, cy, cz, cc, xs, ms):
    """The shortest arc's quaternion ``(dx, dy, dz, dw)`` from ``_arc_axis``'s outputs (all
    scaled by ``|a|^2``; ``cc = |c|^2``): with ``P = m + |x|``, ``(c, P)`` for ``x >= 0`` and
    ``(c P, |c|^2)`` for ``x < 0`` (``m + x = |c|^2 / (m - x)``: no cancellation near 180
    degrees), normalised.  One sqrt and one division."""
    P = ms + abs(xs)
    E = fma(P, P, cc)
    pos = xs >= _ZERO
    N2 = select(pos, E, cc * E)
    inv = _ONE / math.sqrt(max(N2, _TINY))    # (no inf for the batch's ineligible bones)
    Pi = P * inv
    sc = select(pos, inv, Pi)
    return cx * sc, cy * sc, cz * sc, select(pos, Pi, cc * inv)


def limit_cos(limit, cl, k):  # pragma: no cover
    """``cl`` (the scalar limit's ``_limit_cos``, computed once) or ``_limit_cos(limit[k])``."""
    raise NotImplementedError


@overload(limit_cos, jit_options=dict(cache=True), inline="always")
def _limit_cos_impl(limit, cl, k):
    if isinstance(limit, types.Array):
        return lambda limit, cl, k: _limit_cos(F(limit[k]))
    if isinstance(limit, (types.Float, types.Integer)):
        return lambda limit, cl, k: cl
    return None


def scalar_limit_cos(limit):  # pragma: no cover
    """``_limit_cos(limit)`` for a scalar limit, 0 (unused) for an array."""
    raise NotImplementedError


@overload(scalar_limit_cos, jit_options=dict(cache=True), inline="always")
def _scalar_limit_cos_impl(limit):
    if isinstance(limit, types.Array):
        return lambda limit: _ZERO
    if isinstance(limit, (types.Float, types.Integer)):
        return lambda limit: _limit_cos(F(limit))
    return None


def rows(x, a, b):  # pragma: no cover
    """``x[a:b]`` for an array, ``x`` itself for a scalar or None."""
    raise NotImplementedError


@overload(rows, jit_options=dict(cache=True))
def _rows_impl(x, a, b):
    if isinstance(x, types.Array):
        return lambda x, a, b: x[a:b]
    if isinstance(x, (types.NoneType, types.Omitted, types.Float, types.Integer)):
        return lambda x, a, b: x
    return None


def rows3(x, a, b):  # pragma: no cover
    """Rows ``a:b`` of an (n, 3) array; a (3,) array or a coordinate-axis tuple (one axis
    shared by all) unchanged."""
    raise NotImplementedError


@overload(rows3, jit_options=dict(cache=True))
def _rows3_impl(x, a, b):
    if isinstance(x, types.Array) and x.ndim == 2:
        return lambda x, a, b: x[a:b]
    if (isinstance(x, types.Array) and x.ndim == 1) or _coordinate(x) is not None:
        return lambda x, a, b: x
    return None


@jit
def shortest_arc_delta(ax, ay, az, nx, ny, nz, weight, limit):
    """World-space delta rotation (x, y, z, w) turning ``a`` toward ``n`` (scalar form).

    The shortest arc clamped to ``limit`` radians, then scaled by ``weight`` (slerp from
    identity); identity for weight 0.  For scalar callers and tests: the same inline helpers
    and the same choice of path (exact arc or angle) as the batch loops.
    """
    w = _clamp_w(F(weight))
    ax = F(ax)
    ay = F(ay)
    az = F(az)
    cx, cy, cz, xs, ms, wa = _arc_axis(ax, ay, az, F(nx), F(ny), F(nz), w)
    cc = _dot3(cx, cy, cz, cx, cy, cz)
    ym = _nondegenerate(cc, ms, xs)
    if ym == _ZERO:
        cx, cy, cz = _perpendicular(ax, ay, az)
        cc = _dot3(cx, cy, cz, cx, cy, cz)
    if _fast_ok(wa, xs, ms, _limit_cos(F(limit))):
        return _fast_arc(cx, cy, cz, cc, xs, ms)
    ux, uy, uz, z, b2, s2 = _arc_angle(cx, cy, cz, cc, xs, ms, ym)
    sn, cs = _arc_sincos(z, b2, s2, wa, _half_limit(F(limit)))
    return ux * sn, uy * sn, uz * sn, cs


# ------------------------------------------------ parent frames (compile-time: None or array)
def flat(x):  # pragma: no cover
    """``x.reshape(x.size)`` for an array, None for None or a coordinate-axis tuple."""
    raise NotImplementedError


@overload(flat, jit_options=dict(cache=True), inline="always")
def _flat_impl(x):
    if isinstance(x, types.Array):
        return lambda x: x.reshape(x.size)
    if isinstance(x, (types.NoneType, types.Omitted)) or _coordinate(x) is not None:
        return lambda x: None
    return None


def world_rotation(parents, pf, rf, j, buf, i):  # pragma: no cover
    """The world rotation at flat index ``j``: ``rf[j:j+4]``, or ``pf[j:j+4] * rf[j:j+4]``
    with parents (then the parent and local rotations are kept in ``buf`` for the last
    loop)."""
    raise NotImplementedError


@overload(world_rotation, jit_options=dict(cache=True), inline="always")
def _world_rotation_impl(parents, pf, rf, j, buf, i):
    if isinstance(parents, (types.NoneType, types.Omitted)):
        return lambda parents, pf, rf, j, buf, i: (rf[j], rf[j + _U1], rf[j + _U2], rf[j + _U3])

    def impl(parents, pf, rf, j, buf, i):
        lx = rf[j]
        ly = rf[j + _U1]
        lz = rf[j + _U2]
        lw = rf[j + _U3]
        px = pf[j]
        py = pf[j + _U1]
        pz = pf[j + _U2]
        pw = pf[j + _U3]
        buf[_LX + i] = lx
        buf[_LY + i] = ly
        buf[_LZ + i] = lz
        buf[_LW + i] = lw
        buf[_PX + i] = px
        buf[_PY + i] = py
        buf[_PZ + i] = pz
        buf[_PW + i] = pw
        return _qmul(px, py, pz, pw, lx, ly, lz, lw)
    return impl


def in_frame(parents, buf, i, ox, oy, oz, ow):  # pragma: no cover
    """The new world rotation ``o`` in the frame of the input: ``o`` itself, or
    ``conj(parent) * o`` with parents."""
    raise NotImplementedError


@overload(in_frame, jit_options=dict(cache=True), inline="always")
def _in_frame_impl(parents, buf, i, ox, oy, oz, ow):
    if isinstance(parents, (types.NoneType, types.Omitted)):
        return lambda parents, buf, i, ox, oy, oz, ow: (ox, oy, oz, ow)
    return lambda parents, buf, i, ox, oy, oz, ow: _qmul(
        -buf[_PX + i], -buf[_PY + i], -buf[_PZ + i], buf[_PW + i], ox, oy, oz, ow)


def input_rotation(parents, buf, i):  # pragma: no cover
    """The input rotation (world, or local under parents), kept in ``buf``."""
    raise NotImplementedError


@overload(input_rotation, jit_options=dict(cache=True), inline="always")
def _input_rotation_impl(parents, buf, i):
    if isinstance(parents, (types.NoneType, types.Omitted)):
        return lambda parents, buf, i: (buf[_QX + i], buf[_QY + i], buf[_QZ + i], buf[_QW + i])
    return lambda parents, buf, i: (buf[_LX + i], buf[_LY + i], buf[_LZ + i], buf[_LW + i])


BLOCK = 256
# rows of the stage buffer (structure of arrays, BLOCK floats each)
NBUF = 25           # the last 8 rows only with parents (untouched otherwise: no cache cost)
(_QX, _QY, _QZ, _QW, _UX, _UY, _UZ, _Z, _B2, _S2, _WA, _FA, _DX, _DY, _DZ, _DW, _DG,
 _LX, _LY, _LZ, _LW, _PX, _PY, _PZ, _PW) = (U(r * BLOCK) for r in range(NBUF))
_SN = _Z           # loop 3 overwrites the rows it has read
_CS = _B2


@jit
def align_range(rot, parents, axes, normals, weight, limit, out, buf):
    """1BSA for a range of bones: ``out[i]`` = ``rot[i]`` turned so that its axis meets
    ``normals[i]``.

    ``rot`` (m, 4): world rotations, or local ones under ``parents`` (m, 4) world rotations
    (None: no parents; with them the alignment works on world = parent * local and writes
    conj(parent) * new).  ``axes`` (3,) (shared), a coordinate-axis tuple (shared, see
    ``_axis_x``) or (m, 3): bone-local axes; ``weight``
    (strength x influence) and ``limit`` (radians): scalars or (m,) arrays; ``out`` (m, 4)
    may be ``rot`` itself; ``buf``: float32 scratch of ``NBUF * BLOCK``.

    Per block of ``BLOCK`` bones, loops joined by ``buf`` (struct of arrays, in L1):
    (1) the world rotation (parent * local), the axis in world space and the cross / dot
    products (``_arc_axis``; for a coordinate axis the normal in the bone's frame instead,
    ``arc_start``); (F) if any bone has full weight, the exact arcs and which
    bones may use them (``_fast_ok``, ``_fast_arc``); then, unless every
    bone took the exact arc, the angle path: (2) the sqrt and division (``_arc_angle``), a
    fix-up of the rare (near) opposite bones, (3) the polynomials (``_arc_sincos``) and
    the delta (kept from (F) where a bone may use the exact arc); (4) the product of the
    delta with the rotation, the parent frame, renormalisation and the interleaved store.
    As one loop the per-bone chain is longer than the reorder window can overlap
    (latency-bound: 7 ns per bone); split, consecutive bones overlap (3.1 ns with 256-bit
    vectors; a fifth split, rotation apart from the products, gains at 256 bits and loses
    ~4% at 512).  Loop 4 reads the input rotations from ``buf``, so in place (``out`` is
    ``rot``) needs no copy and no loop reads and writes the same caller array (which would
    fail LLVM's runtime alias check and run the scalar loop).  Arrays are walked flat with
    unsigned indices and every helper is inlined: so written, all loops run SIMD (see the
    module docstring).
    """
    prefer_512_bit_vectors()
    cl = scalar_limit_cos(limit)
    rf = rot.reshape(rot.size)
    pf = flat(parents)
    nf = normals.reshape(normals.size)
    af = flat(axes)
    of = out.reshape(out.size)
    n = rot.shape[0]
    for b in range(0, n, BLOCK):
        m = U(min(BLOCK, n - b))
        ub = U(b)
        u4 = _U4 * ub
        u3 = _U3 * ub
        anyfull = False
        for i in range(m):
            k = ub + i
            j = u4 + _U4 * i
            qx, qy, qz, qw = world_rotation(parents, pf, rf, j, buf, i)
            j3 = u3 + _U3 * i
            buf[_QX + i] = qx
            buf[_QY + i] = qy
            buf[_QZ + i] = qz
            buf[_QW + i] = qw
            w = _clamp_w(pick(weight, k))
            cx, cy, cz, xs, ms, wa = arc_start(axes, af, j3, qx, qy, qz, qw, nf[j3],
                                               nf[j3 + _U1], nf[j3 + _U2], w)
            store3(axes, buf, _UX, _UY, _UZ, i, cx, cy, cz)
            buf[_Z + i] = xs
            buf[_S2 + i] = ms
            buf[_WA + i] = wa
            anyfull |= wa >= _ONE     # (a bool reduction: an int64 one halves the SIMD width)
        # the exact-arc path for full-weight bones within their limit (see ``_fast_arc``)
        allfast = False
        anyfast = False
        if anyfull:
            allfast = True
            for i in range(m):
                cx, cy, cz = load3(axes, buf, _UX, _UY, _UZ, i)
                xs = buf[_Z + i]
                ms = buf[_S2 + i]
                cc = sq3(axes, cx, cy, cz)
                wa = buf[_WA + i]
                ok = _fast_ok(wa, xs, ms, limit_cos(limit, cl, ub + i))
                dx, dy, dz, dw = _fast_arc(cx, cy, cz, cc, xs, ms)
                buf[_FA + i] = select(ok, _ONE, _ZERO)
                store3(axes, buf, _DX, _DY, _DZ, i, dx, dy, dz)
                buf[_DW + i] = dw
                # inactive bones (weight 0: feet in the air) keep their rotation whatever the
                # delta, so they do not make a block "mixed"
                allfast &= ok | (wa <= _ZERO)
                anyfast |= ok
        if not allfast:          # the angle path, for the other bones
            anydeg = False
            for i in range(m):
                cx, cy, cz = load3(axes, buf, _UX, _UY, _UZ, i)
                xs = buf[_Z + i]
                ms = buf[_S2 + i]
                cc = sq3(axes, cx, cy, cz)
                ym = _nondegenerate(cc, ms, xs)
                ux, uy, uz, z, b2, s2 = _arc_angle(cx, cy, cz, cc, xs, ms, ym)
                store3(axes, buf, _UX, _UY, _UZ, i, ux, uy, uz)
                buf[_Z + i] = z
                buf[_B2 + i] = b2
                buf[_S2 + i] = s2
                buf[_DG + i] = ym
                anydeg |= ym == _ZERO
            if anydeg:               # rare: (near) opposite bones, again with e x a
                for i in range(m):    # (the world axis recomputed: cheaper than 3 stored rows)
                    if buf[_DG + i] == _ZERO:
                        j3 = u3 + _U3 * i
                        w = _clamp_w(pick(weight, ub + i))
                        px, py, pz, xs, ms = fallback_arc(
                            axes, af, j3, buf[_QX + i], buf[_QY + i], buf[_QZ + i],
                            buf[_QW + i], nf[j3], nf[j3 + _U1], nf[j3 + _U2], w)
                        ux, uy, uz, z, b2, s2 = _arc_angle(px, py, pz, sq3(axes, px, py, pz),
                                                           xs, ms, _ZERO)
                        store3(axes, buf, _UX, _UY, _UZ, i, ux, uy, uz)
                        buf[_Z + i] = z
                        buf[_B2 + i] = b2
                        buf[_S2 + i] = s2
            if anyfast:
                for i in range(m):        # a mixed block: keep the exact arcs
                    sn, cs = _arc_sincos(buf[_Z + i], buf[_B2 + i], buf[_S2 + i], buf[_WA + i],
                                         _half_limit(pick(limit, ub + i)))
                    f = buf[_FA + i] != _ZERO
                    fx, fy, fz = load3(axes, buf, _DX, _DY, _DZ, i)
                    ux, uy, uz = load3(axes, buf, _UX, _UY, _UZ, i)
                    dx = select(f, fx, ux * sn)
                    dy = select(f, fy, uy * sn)
                    dz = select(f, fz, uz * sn)
                    dw = select(f, buf[_DW + i], cs)
                    store3(axes, buf, _DX, _DY, _DZ, i, dx, dy, dz)
                    buf[_DW + i] = dw
            else:                # (no exact arcs: no FA row to read, ~6% faster)
                for i in range(m):
                    sn, cs = _arc_sincos(buf[_Z + i], buf[_B2 + i], buf[_S2 + i], buf[_WA + i],
                                         _half_limit(pick(limit, ub + i)))
                    ux, uy, uz = load3(axes, buf, _UX, _UY, _UZ, i)
                    store3(axes, buf, _DX, _DY, _DZ, i, ux * sn, uy * sn, uz * sn)
                    buf[_DW + i] = cs
        for i in range(m):
            qx = buf[_QX + i]
            qy = buf[_QY + i]
            qz = buf[_QZ + i]
            qw = buf[_QW + i]
            dx, dy, dz = load3(axes, buf, _DX, _DY, _DZ, i)
            ox, oy, oz, ow = apply_delta(axes, dx, dy, dz, buf[_DW + i], qx, qy, qz, qw)
            ox, oy, oz, ow = in_frame(parents, buf, i, ox, oy, oz, ow)
            # renormalise to first order, il = 1 / sqrt(l2) ~ (3 - l2) / 2: removes the
            # float32 drift of a unit input and of the polynomials (|l2 - 1| ~ 1e-7 ->
            # error ~ 1e-14) without a sqrt / division
            il = fma(-_HALF, fma(ox, ox, fma(oy, oy, fma(oz, oz, ow * ow))), F(1.5))
            active = buf[_WA + i] > _ZERO
            rx, ry, rz, rw = input_rotation(parents, buf, i)
            ox = select(active, ox * il, rx)
            oy = select(active, oy * il, ry)
            oz = select(active, oz * il, rz)
            ow = select(active, ow * il, rw)
            j = u4 + _U4 * i
            of[j] = ox
            of[j + _U1] = oy
            of[j + _U2] = oz
            of[j + _U3] = ow


@jit
def align_blocks(rot, parents, axes, normals, weight, limit, out, start, stop, inplace):
    """1BSA for bones [start, stop): one ``align_range`` call over the range.

    ``rot`` (n, 4): world rotations, or local ones under ``parents`` (n, 4) world rotations
    (None: no parents; then the alignment works on world = parent * local and writes
    conj(parent) * new).  In place (``out`` is ``rot``) needs nothing special (see
    ``align_range``); ``inplace`` is kept for the callers' signature.
    """
    buf = np.empty(NBUF * BLOCK, np.float32)
    align_range(rot[start:stop], rows(parents, start, stop), rows3(axes, start, stop),
                normals[start:stop], rows(weight, start, stop), rows(limit, start, stop),
                out[start:stop], buf)


@jit
def align_serial(rot, parents, axes, normals, weight, limit, out, inplace):
    """1BSA over the whole batch on one thread (see ``align_blocks``)."""
    align_blocks(rot, parents, axes, normals, weight, limit, out, 0, rot.shape[0], inplace)


CHUNK = 2048


@jit_parallel
def align_parallel(rot, parents, axes, normals, weight, limit, out, inplace):
    """1BSA over the batch in chunks of ``CHUNK`` bones across threads.

    Every bone goes through the same ``align_range`` code as in ``align_serial``, with no
    shared scratch (each chunk has its own buffers) and no reduction, each chunk in the
    caller's floating-point mode (numba's worker threads keep their own: with flush-to-zero
    on, parallel and serial bits differed on bones with denormal values; found by a
    review): identical bits.
    """
    n = rot.shape[0]
    nchunks = (n + CHUNK - 1) // CHUNK
    mode = flush_denormals()            # (reads the caller's mode; put back at once)
    restore_fp_mode(mode)
    for c in prange(nchunks):
        own = flush_denormals()
        restore_fp_mode(mode)
        s0 = c * CHUNK
        align_blocks(rot, parents, axes, normals, weight, limit, out, s0, min(n, s0 + CHUNK),
                     inplace)
        restore_fp_mode(own)


# Entry points for a shared coordinate axis ``c e_k``: ``c`` is passed as a float32 and the
# tuple built here (numba's dispatcher types a tuple argument in Python: ~2 us a call).
# Plain ``jit``: the threads are ``align_parallel``'s, compiled with its own options.  Six
# written-out functions, not a factory: numba's disk cache tells functions apart by name
# and source line, so closures made by one factory would share (and overwrite) one entry.
@jit
def align_serial_x(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_serial`` with the shared axis (c, 0, 0)."""
    align_serial(rot, parents, (c, None, None), normals, weight, limit, out, inplace)


@jit
def align_serial_y(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_serial`` with the shared axis (0, c, 0)."""
    align_serial(rot, parents, (None, c, None), normals, weight, limit, out, inplace)


@jit
def align_serial_z(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_serial`` with the shared axis (0, 0, c)."""
    align_serial(rot, parents, (None, None, c), normals, weight, limit, out, inplace)


@jit
def align_parallel_x(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_parallel`` with the shared axis (c, 0, 0)."""
    align_parallel(rot, parents, (c, None, None), normals, weight, limit, out, inplace)


@jit
def align_parallel_y(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_parallel`` with the shared axis (0, c, 0)."""
    align_parallel(rot, parents, (None, c, None), normals, weight, limit, out, inplace)


@jit
def align_parallel_z(rot, parents, c, normals, weight, limit, out, inplace):
    """``align_parallel`` with the shared axis (0, 0, c)."""
    align_parallel(rot, parents, (None, None, c), normals, weight, limit, out, inplace)


_COORDINATE_KERNELS = ((align_serial_x, align_serial_y, align_serial_z),
                       (align_parallel_x, align_parallel_y, align_parallel_z))


def kernel_for(axes, parallel):
    """``(kernel, axes_argument)`` for ``align_*(rot, parents, axes_argument, ...)``.

    A (3,) ``axes`` with exactly two zero components and a third ``c`` at index k with
    ``1e-3 <= |c| <= 1e3`` takes ``align_serial_k`` / ``align_parallel_k`` with
    ``np.float32(c)`` (solved in the bone's frame, ``_local_arc_x``, where only the sign of
    ``c`` counts); any other ``axes`` (per-bone, shared along no coordinate axis, or a
    coordinate axis so short or long that the general path's bounds on ``|axis|`` could
    decide differently: zero, NaN and inf among them) takes ``align_serial`` /
    ``align_parallel`` with ``axes`` itself.
    """
    general = (align_parallel if parallel else align_serial), axes
    if axes.ndim != 1:
        return general
    x, y, z = axes.tolist()          # plain floats: this runs on every call
    if y == 0.0 and z == 0.0:
        k, c = 0, x
    elif x == 0.0 and z == 0.0:
        k, c = 1, y
    elif x == 0.0 and y == 0.0:
        k, c = 2, z
    else:
        return general
    if 1e-3 <= abs(c) <= 1e3:        # (NaN fails both comparisons)
        return _COORDINATE_KERNELS[parallel][k], F(c)
    return general


@jit
def all_in_range(x, lo, hi):
    """True when every value of the float32 (n,) ``x`` is finite and in [lo, hi] (one SIMD
    pass: a bool AND reduction vectorises, a float min / max one does not without
    fastmath)."""
    ok = True
    for i in range(x.shape[0]):
        v = x[i]
        ok &= (v >= lo) & (v <= hi) & (abs(v) < _INF)    # NaN fails every comparison
    return ok


# --------------------------------------------------------------------- contact step
@jit_inline
def ground_contact(hit, normal, i, ux, uy, uz):
    """Whether ray hit i is a foot contact: a hit whose normal (turned by ``Terrain.raycast``
    to face the ray) has an upward component (along the unit up ``u``).  A ray meeting the
    ground from below (its start was under the terrain) or an overhang's underside is none
    (see ``contact_finish``)."""
    return hit[i] and (normal[i, 0] * ux + normal[i, 1] * uy + normal[i, 2] * uz) > 0.0


@jit_inline
def ray1_item(ax, ay, az, cx, cy, cz, reach, ux, uy, uz):
    """Ray 1 of one item (float64 scalars): the unit direction from the parent ``a`` toward
    the bone ``c`` (-u, straight down, for a zero a->c) and the max distance ``|c - a| +
    reach``; the ray starts at ``a``."""
    dx = cx - ax
    dy = cy - ay
    dz = cz - az
    l2 = dx * dx + dy * dy + dz * dz
    if l2 > 1e-24:
        ln = math.sqrt(l2)
        return dx / ln, dy / ln, dz / ln, ln + reach
    return -ux, -uy, -uz, reach


@jit_inline
def ray2_item(cx, cy, cz, px, py, pz, nx, ny, nz, limb, reach):
    """Ray 2 of one item with a ray-1 ground contact (point ``p``, normal ``n``): its origin,
    ``depth + limb`` above the bone ``c`` along ``n`` (``depth`` >= 0: how far ``c`` lies
    below the contact plane), and its max distance; the ray runs along ``-n``."""
    depth = (px - cx) * nx + (py - cy) * ny + (pz - cz) * nz
    up = max(depth, 0.0) + limb
    return cx + up * nx, cy + up * ny, cz + up * nz, up + reach


@jit_inline
def hover_influence(cx, cy, cz, sx, sy, sz, nx, ny, nz, off, limb, lo, hi):
    """The contact window's influence of a bone ``c`` over a surface point ``s`` with unit
    normal ``n``: ``hover = dot(c - s, n) - off`` normalised by ``limb``; 1 at or below
    ``lo`` (penetrating, hover < 0, included), 0 at or above ``hi``, linear between."""
    hover = (cx - sx) * nx + (cy - sy) * ny + (cz - sz) * nz - off
    x = select(limb > 0.0, hover / limb, select(hover <= 0.0, 0.0, np.inf))
    if hover <= 0.0 or x <= lo:
        return 1.0
    if x >= hi:
        return 0.0
    return (hi - x) / (hi - lo)


@jit
def contact_ray1(parent_pos, bone_pos, reach, origins, dirs, maxd, ux, uy, uz):
    """Ray 1 per item: from the parent toward the bone, reaching ``reach[i]`` past the bone.

    A zero parent->bone vector falls back to straight down (-u, the unit up).
    """
    n = parent_pos.shape[0]
    for i in range(n):
        ax = np.float64(parent_pos[i, 0])
        ay = np.float64(parent_pos[i, 1])
        az = np.float64(parent_pos[i, 2])
        dx, dy, dz, m = ray1_item(ax, ay, az, np.float64(bone_pos[i, 0]),
                                  np.float64(bone_pos[i, 1]), np.float64(bone_pos[i, 2]),
                                  np.float64(reach[i]), ux, uy, uz)
        origins[i, 0] = ax
        origins[i, 1] = ay
        origins[i, 2] = az
        dirs[i, 0] = dx
        dirs[i, 1] = dy
        dirs[i, 2] = dz
        maxd[i] = m


@jit
def contact_ray2(bone_pos, limb, reach, hit1, point1, normal1, origins, dirs, maxd, ux, uy,
                 uz):
    """Ray 2 per item: from above the bone back down along the ray-1 normal.

    Starts ``depth + limb`` above the bone along the normal, where ``depth`` (>= 0) is how far
    the bone lies below the ray-1 contact plane, so a bone up to a full limb length (and more)
    below the ground is still found from above; reaches ``reach`` past the bone.
    Items without a ray-1 ground contact (no hit, or a hit from below: see ``contact_finish``)
    get a zero direction (a documented miss).
    """
    n = bone_pos.shape[0]
    for i in range(n):
        cx = np.float64(bone_pos[i, 0])
        cy = np.float64(bone_pos[i, 1])
        cz = np.float64(bone_pos[i, 2])
        if ground_contact(hit1, normal1, i, ux, uy, uz):
            nx = np.float64(normal1[i, 0])
            ny = np.float64(normal1[i, 1])
            nz = np.float64(normal1[i, 2])
            ox, oy, oz, m = ray2_item(cx, cy, cz, np.float64(point1[i, 0]),
                                      np.float64(point1[i, 1]), np.float64(point1[i, 2]), nx, ny,
                                      nz, np.float64(limb[i]), np.float64(reach[i]))
            origins[i, 0] = ox
            origins[i, 1] = oy
            origins[i, 2] = oz
            dirs[i, 0] = -nx
            dirs[i, 1] = -ny
            dirs[i, 2] = -nz
            maxd[i] = m
        else:
            origins[i, 0] = cx
            origins[i, 1] = cy
            origins[i, 2] = cz
            dirs[i, 0] = 0.0
            dirs[i, 1] = 0.0
            dirs[i, 2] = 0.0
            maxd[i] = 0.0


@jit
def contact_finish(bone_pos, limb, offset, dmin, dmax, hit1, point1, normal1,
                   hit2, point2, normal2, points, normals, hit, influence, ux, uy, uz):
    """Contact point (surface + offset along the normal), normal, hit and influence per item.

    ``hover = dot(bone - surface, normal) - offset`` normalised by the limb length; influence is
    1 at or below ``dmin`` (penetration included), 0 at or above ``dmax``, linear in between.
    Ray 2 refines ray 1; when ray 2 misses, ray 1's contact is kept.  No ray-1 hit: hit False,
    influence 0, point = the bone, normal = the unit up ``u`` (a solver given influence 0
    leaves the bone).

    Ground faces up: a hit whose normal (which ``Terrain.raycast`` turns to face the ray) has
    no component along ``u`` is not a foot contact -- the ray met the ground from below (its start was
    under the terrain: a parent inside a cliff, ray 2 started inside a wall) or the underside
    of an overhang.  Such a ray 1 means no contact; such a ray 2 is ignored (ray 1's contact
    kept).  Without this, on cliff-like ground (the elevation model in raw metres) a third of
    the contacts had downward normals, turning feet upside down.
    """
    n = bone_pos.shape[0]
    for i in range(n):
        cx = np.float64(bone_pos[i, 0])
        cy = np.float64(bone_pos[i, 1])
        cz = np.float64(bone_pos[i, 2])
        if not ground_contact(hit1, normal1, i, ux, uy, uz):
            hit[i] = False
            influence[i] = 0.0
            points[i, 0] = cx
            points[i, 1] = cy
            points[i, 2] = cz
            normals[i, 0] = ux
            normals[i, 1] = uy
            normals[i, 2] = uz
            continue
        if ground_contact(hit2, normal2, i, ux, uy, uz):
            sx = np.float64(point2[i, 0])
            sy = np.float64(point2[i, 1])
            sz = np.float64(point2[i, 2])
            nx = np.float64(normal2[i, 0])
            ny = np.float64(normal2[i, 1])
            nz = np.float64(normal2[i, 2])
        else:
            sx = np.float64(point1[i, 0])
            sy = np.float64(point1[i, 1])
            sz = np.float64(point1[i, 2])
            nx = np.float64(normal1[i, 0])
            ny = np.float64(normal1[i, 1])
            nz = np.float64(normal1[i, 2])
        off = np.float64(offset[i])
        hit[i] = True
        influence[i] = hover_influence(cx, cy, cz, sx, sy, sz, nx, ny, nz, off,
                                       np.float64(limb[i]), np.float64(dmin[i]),
                                       np.float64(dmax[i]))
        points[i, 0] = sx + off * nx
        points[i, 1] = sy + off * ny
        points[i, 2] = sz + off * nz
        normals[i, 0] = nx
        normals[i, 1] = ny
        normals[i, 2] = nz
