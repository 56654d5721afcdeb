"""Two-bone IK for limbs (thigh/shin/foot, upper arm/forearm/hand), single and batched.

Analytic and exact: the knee angle from the cosine rule and the swing toward the target are
composed into one world rotation per bone, so forward kinematics of the result puts the
effector on every reachable target.  See ``two_joint_ik`` and ``two_bone_ik_batch``.

Status codes are bit flags (combine with ``|``, test with ``&``); ``reached`` is
``status & MISSED == 0``:

=====================  ====  ==========================================================
``OK``                 0     solved; the effector is on the target
``UNREACHABLE``        1     target distance outside ``[||ab|-|bc|| + eps, |ab|+|bc| - eps]``;
                             the limb points at the target at the clamped distance
``SOFTENED``           2     soft IK held the effector short of the target
``TARGET_AT_ROOT``     4     ``t == a``: no direction; bone A's current direction is used
``ZERO_LENGTH_BONE``   8     a bone has no length: rotations left exactly as they were
``DEGENERATE_PLANE``   16    bend plane undefined (straight limb with its hint along the limb,
                             pole on the root-target line, target along the plane normal):
                             a fallback plane is used, the target is still reached
``NON_UNIT_QUATERNION`` 32   an input quaternion was not unit length; it is used normalised
                             (one of squared norm <= 1e-30, a zero one among them, counts as
                             identity) and the outputs are unit (at weight 0: unchanged)
``PARTIAL_WEIGHT``     64    ``weight < 1``: blended short of the solution
``NON_FINITE``         128   NaN/inf in the limb's input (batch only: the single call raises),
                             or finite values whose squared lengths / norms overflow the float
                             type (or, a guard, frames that collapse to zero in rounding; none
                             known for bones above the 1e-15 taken for zero): rotations left
                             exactly as they were
=====================  ====  ==========================================================

A target directly behind the root is not degenerate here: the limb swings round in its bend
plane and reaches it (status ``OK``).
"""
import numpy as np

from . import _threads
from . import _validate as V
from ._kernels import two_bone as K
from ._kernels.two_bone import (  # noqa: F401  (re-exported constants)
    DEGENERATE_PLANE,
    MISSED,
    NON_FINITE,
    NON_UNIT_QUATERNION,
    OK,
    PARTIAL_WEIGHT,
    SOFTENED,
    TARGET_AT_ROOT,
    UNREACHABLE,
    ZERO_LENGTH_BONE,
)

__all__ = [
    "two_joint_ik", "two_bone_ik_batch", "warmup", "status_names",
    "OK", "UNREACHABLE", "SOFTENED", "TARGET_AT_ROOT", "ZERO_LENGTH_BONE",
    "DEGENERATE_PLANE", "NON_UNIT_QUATERNION", "PARTIAL_WEIGHT", "NON_FINITE", "MISSED",
]

_NAMES = (
    (UNREACHABLE, "UNREACHABLE"), (SOFTENED, "SOFTENED"), (TARGET_AT_ROOT, "TARGET_AT_ROOT"),
    (ZERO_LENGTH_BONE, "ZERO_LENGTH_BONE"), (DEGENERATE_PLANE, "DEGENERATE_PLANE"),
    (NON_UNIT_QUATERNION, "NON_UNIT_QUATERNION"), (PARTIAL_WEIGHT, "PARTIAL_WEIGHT"),
    (NON_FINITE, "NON_FINITE"),
)



def status_names(status):
    """Readable names of the bits set in one status value: ``status_names(5)`` ->
    ``['UNREACHABLE', 'TARGET_AT_ROOT']``; ``['OK']`` for 0.  ``status``: an int (or numpy
    integer, e.g. an element of the batch's uint8 status array) in [0, 255]."""
    status = V.integer("status", status, minimum=0)
    if status > 255:
        raise ValueError(f"status: expected a status value in [0, 255] (bit flags), got {status}")
    names = [n for bit, n in _NAMES if status & bit]
    return names or ["OK"]


def _arrays(specs, dtype, writable=False):
    """``V.array`` for each (name, array, shape), with a fast path for valid input: V.array
    builds its error text eagerly (about 1 us per call), too much for a per-limb call."""
    for name, x, shape in specs:
        if not (type(x) is np.ndarray and x.dtype == dtype and x.shape == shape
                and x.flags.c_contiguous and (not writable or x.flags.writeable)):
            V.array(name, x, shape, dtype, writable=writable)


def _float_dtype(name, x):
    if not isinstance(x, np.ndarray):
        raise TypeError(
            f"{name}: expected a numpy array (float32 or float64), got {type(x).__name__}; "
            "use np.asarray(x, dtype=np.float32)"
        )
    if x.dtype not in (np.float32, np.float64):
        raise TypeError(f"{name}: expected float32 or float64, got {x.dtype}; use x.astype(np.float32)")
    return x.dtype


def _soften(soften):
    return V.real("soften", soften, minimum=0.0, maximum=1.0)


def two_joint_ik(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0, soften=0.0,
                 return_status=False):
    """Solve one two-bone limb; writes ``a_lr`` and ``b_lr`` in place.

    a, b, c : (3,) world positions of the root A, the mid joint B and the effector C.
    t : (3,) world target.   pole : optional (3,) world point the knee/elbow bends toward;
        without one the limb keeps its current bend plane, turned the least that makes it
        contain the target.  A straight limb takes the plane a limb bent slightly toward
        bone B's local -Z would have, turned the same way: the knee goes toward -Z for
        targets along the limb, and for others stays on the side a bent limb's knee would
        (so not always toward -Z, as a pole there would make it: pass ``pole`` for that).
    eps : float >= 0, keeps the limb off full extension and off full fold: the target
        distance is clamped to ``[||ab|-|bc|| + eps, |ab|+|bc| - eps]`` (an eps above the
        shorter bone empties it: ``|ab|+|bc| - eps`` then, but never below ``||ab|-|bc||``).
    a_gr, b_gr : (4,) current world rotations of bones A and B (x, y, z, w).
    a_lr, b_lr : (4,) local rotations of A and B, written in place (unit length on output,
        except at ``weight`` 0, which leaves them exactly as they were).
    weight : float, 0 = unchanged, 1 = full solve; a shortest-path normalised blend between.
    soften : float in [0, 1], soft IK: fraction of the reach over which the effector eases
        toward full extension instead of snapping straight (0 = off).

    All arrays are one dtype, float32 or float64 (C-contiguous); float64 computes in float64.
    Returns ``True`` when the effector reached the target (``status & MISSED == 0``), or the
    int status bit set when ``return_status=True``.  Rejected input (wrong dtype, shape or
    layout, read-only or aliased outputs, NaN/inf in any array, options out of range) raises
    TypeError / ValueError before anything is written.
    """
    dt = _float_dtype("a", a)
    _arrays((("a", a, (3,)), ("b", b, (3,)), ("c", c, (3,)), ("t", t, (3,)),
             ("a_gr", a_gr, (4,)), ("b_gr", b_gr, (4,))), dt)
    # read-only inputs (a pose's frozen arrays) as writable copies of their 3-4 numbers: the
    # kernel is compiled for writable arrays, and a read-only one failed inside numba's
    # typing, naming no argument (found by a review)
    a, b, c, t, a_gr, b_gr = (x if x.flags.writeable else x.copy() for x in (a, b, c, t, a_gr, b_gr))
    _arrays((("a_lr", a_lr, (4,)), ("b_lr", b_lr, (4,))), dt, writable=True)
    if pole is not None:
        _arrays((("pole", pole, (3,)),), dt)
        pole = pole if pole.flags.writeable else pole.copy()
    eps = V.real("eps", eps, minimum=0.0)
    weight = V.real("weight", weight, minimum=0.0, maximum=1.0)
    soften = _soften(soften)
    f = dt.type
    st = K.two_joint_ik_kernel(a, b, c, t, f(eps), a_gr, b_gr, a_lr, b_lr,
                               a if pole is None else pole, pole is not None, f(weight), f(soften))
    if st < 0:   # the kernel found aliasing (-2) or non-finite input (-1) and wrote nothing
        V.no_alias([("a_lr", a_lr), ("b_lr", b_lr)],
                   [("a", a), ("b", b), ("c", c), ("t", t), ("a_gr", a_gr), ("b_gr", b_gr), ("pole", pole)])
        for name, x in (("a", a), ("b", b), ("c", c), ("t", t), ("a_gr", a_gr), ("b_gr", b_gr),
                        ("a_lr", a_lr), ("b_lr", b_lr), ("pole", pole)):
            if x is not None:
                V.finite(name, x)
        raise ValueError("two_joint_ik: invalid input")  # pragma: no cover (checks above name it)
    return st if return_status else (st & MISSED) == 0


def two_bone_ik_batch(a, b, c, t, eps, a_gr, b_gr, a_lr, b_lr, pole=None, weight=1.0,
                      soften=0.0, status=None, reached=None, parallel=False):
    """Solve N limbs in one njit call (struct of arrays: one array per field, limb i in row i).

    a, b, c, t : (N, 3) float32 root, mid, effector and target world positions.
    a_gr, b_gr : (N, 4) float32 world rotations of bones A and B (x, y, z, w).
    a_lr, b_lr : (N, 4) float32 local rotations, written in place.
    pole : optional (N, 3) float32 world pole points (every limb uses its pole).
    weight : float for every limb, or (N,) float32 per limb; values are clamped to [0, 1]
        and NaN counts as 0 (not checked here, to keep the per-frame path one pass).
    eps, soften : floats as in ``two_joint_ik``.
    status : optional (N,) uint8 output of status bits (allocated when None).
    reached : optional (N,) bool output.
    parallel : spread limbs over threads (prange); bit-identical to the serial path.

    Returns ``status``.  Every limb gives the same bits as ``two_joint_ik`` on float32 rows.
    Nothing is raised from inside the batch: a degenerate limb is reported in ``status``.
    Non-finite input is not rejected: a limb with NaN/inf anywhere in its positions, pole or
    rotations keeps its rotations exactly as they were and gets status ``NON_FINITE``
    (not reached); the other limbs are unaffected.
    """
    for name, x, k in (("a", a, 3), ("b", b, 3), ("c", c, 3), ("t", t, 3),
                       ("a_gr", a_gr, 4), ("b_gr", b_gr, 4)):
        V.array(name, x, (None, k), np.float32)
    V.array("a_lr", a_lr, (None, 4), np.float32, writable=True)
    V.array("b_lr", b_lr, (None, 4), np.float32, writable=True)
    arrays = [("a", a), ("b", b), ("c", c), ("t", t), ("a_gr", a_gr), ("b_gr", b_gr),
              ("a_lr", a_lr), ("b_lr", b_lr)]
    if pole is not None:
        V.array("pole", pole, (None, 3), np.float32)
        arrays.append(("pole", pole))
    has_weight = not isinstance(weight, (int, float, np.floating, np.integer)) or isinstance(weight, bool)
    if has_weight:
        V.array("weight", weight, (None,), np.float32)
        arrays.append(("weight", weight))
        w0 = np.float32(1.0)
    else:
        w0 = np.float32(V.real("weight", weight, minimum=0.0, maximum=1.0))
    if status is not None:
        V.array("status", status, (None,), np.uint8, writable=True)
        arrays.append(("status", status))
    if reached is not None:
        V.array("reached", reached, (None,), np.bool_, writable=True)
        arrays.append(("reached", reached))
    n = V.same_len(arrays)
    eps = np.float32(V.real("eps", eps, minimum=0.0))
    soften = np.float32(_soften(soften))
    parallel = _threads.parallel(parallel)
    V.no_alias(
        [("a_lr", a_lr), ("b_lr", b_lr), ("status", status), ("reached", reached)],
        [("a", a), ("b", b), ("c", c), ("t", t), ("a_gr", a_gr), ("b_gr", b_gr),
         ("pole", pole), ("weight", weight if has_weight else None)],
    )
    if status is None:
        status = np.empty(n, np.uint8)
    kern = K.two_bone_batch_parallel if parallel else K.two_bone_batch
    kern(a, b, c, t, a if pole is None else pole, pole is not None, eps, soften,
         weight if has_weight else w0, a_gr, b_gr, a_lr, b_lr, status, reached)
    return status


def warmup():
    """Compile (or load from the on-disk cache) every kernel of this module on tiny inputs."""
    for dt in (np.float32, np.float64):
        a = np.zeros(3, dt)
        b = np.array([0, -1, 0.1], dt)
        c = np.array([0, -2, 0], dt)
        q = np.array([0, 0, 0, 1], dt)
        two_joint_ik(a, b, c, np.array([0.5, -1.5, 0], dt), 0.01, q, q.copy(), q.copy(), q.copy())
    n = 2
    p = np.zeros((n, 3), np.float32)
    p2 = np.tile(np.array([0, -1, 0.1], np.float32), (n, 1))
    p3 = np.tile(np.array([0, -2, 0], np.float32), (n, 1))
    q = np.tile(np.array([0, 0, 0, 1], np.float32), (n, 1))
    w = np.ones(n, np.float32)
    r = np.empty(n, np.bool_)
    for par in (False, True):
        # the variants a frame uses: one weight or per-limb weights, with or without reached
        two_bone_ik_batch(p, p2, p3, p3 * 0.5, 0.01, q, q.copy(), q.copy(), q.copy(), parallel=par)
        two_bone_ik_batch(p, p2, p3, p3 * 0.5, 0.01, q, q.copy(), q.copy(), q.copy(), reached=r,
                          parallel=par)
        two_bone_ik_batch(p, p2, p3, p3 * 0.5, 0.01, q, q.copy(), q.copy(), q.copy(), weight=w,
                          reached=r, parallel=par)
        two_bone_ik_batch(p, p2, p3, p3 * 0.5, 0.01, q, q.copy(), q.copy(), q.copy(), weight=w,
                          parallel=par)
