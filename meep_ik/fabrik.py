"""FABRIK (Forward And Backward Reaching IK) for chains of any length.

Public, validating wrappers over the njit kernels in ``meep_ik._kernels.fabrik``:

* :func:`fabrik3d_solve_primitive` - one chain as a packed float32 XYZ buffer ``(3n,)``.
* :func:`fabrik_solve` - one chain as ``(n, 3)`` positions and ``(n, 4)`` world rotations.
* :func:`fabrik_solve_batch` - many chains of one length, lock-step, optionally parallel.
* :func:`fabrik_solve_ragged` - many chains of mixed lengths packed end to end.

Semantics (SEMANTICS.md section 1): the root is pinned on ``origin``; an unreachable target
(``|target - origin| > sum(lengths)``) lays the chain straight toward it without iterating;
otherwise backward + forward passes repeat until the squared tip-to-target distance is
``<= distance_tolerance`` or ``max_iterations`` passes ran.  Coincident joints, zero-length
bones and ``target == origin`` are handled: finite input never gives NaN (a joint with no
direction to its neighbour steps along the origin-to-target direction, or +Y when target ==
origin).  A chain lying on the line through origin and target (a straight pose aimed
through the target, all joints on the origin), which no pass can bend off that line, is first
bent into a shallow bow toward a fixed perpendicular of the line (interior joint j moved
c x the shorter of the chain lengths before and after it, c = min(0.1, sqrt(1 - (D / total)^2))
for a target at distance D: no bow at full reach; joints within 1e-6 rad of the line count as
on it), so a reachable target is reached there too; not with joint limits, which a bend might
break.  (Chains near the line, or targets near full reach, converge slowly, as FABRIK does.)  A chain already solved on entry (root exactly on ``origin``, tip within tolerance,
every bone at its length to rtol 1e-5) is left untouched with 0 passes.  Optional joint limits
(cones and hinges) are off by default and cost nothing then.

Bad input (dtype, shape, layout, read-only or aliased buffers, NaN/inf anywhere, negative
lengths) raises TypeError/ValueError before any buffer is written.  Coordinates are float32:
far from the world origin the stored joints carry float32 rounding (about 1e-3 m at 1e4 m), so
bone lengths hold to that absolute error there; and coordinate differences or length sums that
overflow float32 (beyond about 1e18, squared) are outside what the solver supports.
"""
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numba
import numpy as np

from . import _threads
from . import _validate as V
from ._kernels import fabrik as K

__all__ = [
    "FabrikResult",
    "FabrikBatchResult",
    "fabrik3d_solve_primitive",
    "fabrik_solve",
    "fabrik_solve_batch",
    "fabrik_solve_ragged",
    "warmup",
]

SCRATCH_JOINTS = 64


class FabrikResult(NamedTuple):
    """Outcome of one chain: passes run (0 = nothing to iterate) and final squared tip error."""
    iterations: int
    distance_sq: float


class FabrikBatchResult(NamedTuple):
    """Per-chain outcome of a batch: ``iterations`` (m,) int32, ``distance_sq`` (m,) float32."""
    iterations: np.ndarray
    distance_sq: np.ndarray


# One preallocated scratch per Python thread: kernels release the GIL, so a scratch shared by
# threads would let two solves overwrite each other's workspace.
_tls = threading.local()
_NO_ROT = np.zeros((0, 4), np.float32)
_NO_CONE = np.zeros(0, np.float32)
_NO_HINGE = np.zeros((0, 3), np.float32)


_TOKENS = {}
# fabrik_solve_ragged: a chain length with at least this many chains is solved in lock-step
RAGGED_LOCKSTEP_MIN = 64


def _token(n):
    """``(0,) * n``: the lock-step kernels are compiled per chain length, read from its type."""
    t = _TOKENS.get(n)
    if t is None:
        t = _TOKENS[n] = (0,) * n
    return t


# numba cannot unpack a tuple of more than 100 elements inside a parallel region
# (UnsupportedParforsError), and the lock-step kernels take the chain length from one: longer
# chains run the serial kernel on whole blocks of chains in Python threads (the kernels
# release the GIL), the same code per chain, so the same bits as serial
_PARFOR_TUPLE_MAX = 100


def _lockstep(parallel, P, L, O, T, R, do_rot, it, tol, iters, d2, n):
    """The unconstrained lock-step batch kernel for chains of ``n`` joints."""
    tok = _token(n)
    if not parallel:
        K.solve_batch(P, L, O, T, R, do_rot, it, tol, iters, d2, tok)
        return
    if n <= _PARFOR_TUPLE_MAX:
        K.solve_batch_parallel(P, L, O, T, R, do_rot, it, tol, iters, d2, tok)
        return
    m = P.shape[0]
    blocks = -(-m // K.BLOCK)
    workers = max(1, min(numba.get_num_threads(), blocks))
    step = -(-blocks // workers) * K.BLOCK

    def run(a):
        b = min(m, a + step)
        K.solve_batch(P[a:b], L if L.shape[0] == 1 else L[a:b], O[a:b], T[a:b], R[a:b], do_rot,
                      it, tol, iters[a:b], d2[a:b], tok)

    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(run, range(0, m, step)))


def _scratch():
    """Per-thread workspace for one chain of up to 64 joints on the joint-limit path."""
    s = getattr(_tls, "scratch", None)
    if s is None:
        s = _tls.scratch = np.empty((K.workspace_rows(SCRATCH_JOINTS), 1), np.float32)
    return s


def _before(n):
    """Per-thread (64, 3) scratch for the pre-solve pose of ``fabrik_solve``; longer chains allocate."""
    if n > SCRATCH_JOINTS:
        return np.empty((n, 3), np.float32)
    s = getattr(_tls, "before", None)
    if s is None:
        s = _tls.before = np.empty((SCRATCH_JOINTS, 3), np.float32)
    return s


_BAD = {1: ("positions", "contains NaN or inf; pass finite values"),
        2: ("lengths", "contains NaN or inf; pass finite values"),
        3: ("lengths", "contains negative values; bone lengths must be >= 0"),
        4: ("origin", "contains NaN or inf; pass finite values"),
        5: ("target", "contains NaN or inf; pass finite values"),
        6: ("rotations", "contains NaN or inf; pass finite values"),
        7: ("positions", "shares memory with lengths; the solver writes positions while reading lengths, pass separate arrays"),
        8: ("positions", "shares memory with origin; the solver writes positions while reading origin, pass separate arrays"),
        9: ("positions", "shares memory with target; the solver writes positions while reading target, pass separate arrays"),
        10: ("rotations", "shares memory with positions, lengths, origin or target; pass separate arrays")}


_BAD_BATCH = {1: _BAD[1], 2: _BAD[2], 3: _BAD[3], 4: ("origins", _BAD[4][1]), 5: ("targets", _BAD[5][1])}


def _raise_bad(code):
    name, why = _BAD[code]
    raise ValueError(f"{name}: {why}")


def _check_values(pos, lengths, origin, target):
    """Finite / non-negative checks in one njit scan (cheaper than four numpy reductions)."""
    code = K.check_chain(pos, lengths, origin, target)
    if code:
        _raise_bad(code)


def _check_common(max_iterations, distance_tolerance):
    it = V.integer("max_iterations", max_iterations, minimum=1)
    tol = V.real("distance_tolerance", distance_tolerance, minimum=0.0)
    # a tolerance beyond float32's range means "any distance": clamp instead of overflowing;
    # rounded down, never up (the kernels compare float32 squared distances with it: rounded
    # to nearest, a chain whose error is exactly the float32 above the tolerance counted as
    # solved without a pass)
    t32 = np.float32(min(tol, float(np.finfo(np.float32).max)))
    if float(t32) > tol:
        t32 = np.nextafter(t32, np.float32(-np.inf))
    return it, t32


def _check_lengths(lengths, n, shape, name="lengths", values=True):
    V.array(name, lengths, shape)
    if lengths.shape[-1] != n - 1:
        raise ValueError(
            f"{name}: expected {n - 1} bone lengths for {n} joints (lengths[i] = joint i to i+1), "
            f"got {lengths.shape[-1]}"
        )
    if values:
        V.finite(name, lengths)
        V.non_negative(name, lengths)


def _check_limits(cone_limits, hinge_axes, n):
    """Normalise the optional joint limits; returns (limited, cone (n-1,), hinge (n-1, 3))."""
    if cone_limits is None and hinge_axes is None:
        return False, _NO_CONE, _NO_HINGE
    if cone_limits is None:
        cone = np.full(n - 1, np.pi, np.float32)
    else:
        cone = V.array("cone_limits", cone_limits, (n - 1,))
        V.finite("cone_limits", cone)
        if (cone < 0).any():
            raise ValueError("cone_limits: contains negative values; cone limits are angles in radians >= 0 "
                             "(pi or more for no limit)")
    if hinge_axes is None:
        hinge = np.zeros((n - 1, 3), np.float32)
    else:
        V.array("hinge_axes", hinge_axes, (n - 1, 3))
        V.finite("hinge_axes", hinge_axes)
        # float64: a float32 norm rounds rows below ~2.6e-23 to 0 (they passed as "no hinge",
        # and the kernel took them as a hinge of that length: bones shrank; found by a review)
        zero = ~hinge_axes.any(axis=1)
        norms = np.linalg.norm(hinge_axes.astype(np.float64), axis=1)
        if (~zero & (np.abs(norms - 1) > 1e-3)).any():
            raise ValueError("hinge_axes: each row must be a unit axis, or zeros for no hinge; normalise the rows")
        hinge = hinge_axes
    return True, cone, hinge


def fabrik3d_solve_primitive(positions, lengths, origin, target, max_iterations=4,
                             distance_tolerance=1e-7, *, cone_limits=None, hinge_axes=None):
    """Solve one chain in place on a packed XYZ buffer.

    positions: float32 (3n,), joint j at ``positions[3j:3j+3]``, root first; written in place.
    lengths: float32 (n-1,), ``lengths[i]`` = distance from joint i to joint i+1 (>= 0).
    origin, target: float32 (3,) root anchor and goal of the tip.
    max_iterations: passes (backward + forward) at most, >= 1.
    distance_tolerance: early exit when the *squared* tip-to-target distance is <= this.
    cone_limits: optional float32 (n-1,), radians: bone i may turn at most this far from bone
        i-1 (bone 0: from its direction before the solve, or the origin-to-target direction
        when bone 0 starts with no length).
    hinge_axes: optional float32 (n-1, 3) unit world axes (zero row = none; rows within 1e-3 of
        unit length are accepted and renormalised): bone i stays in the plane perpendicular to
        its axis.  Where a cone and a hinge conflict the hinge wins (the cone is measured to the
        previous bone projected into the hinge plane).  With limits the unreachable shortcut is
        not taken, and a chain already solved on entry is returned as it was, limits unchecked.

    Without limits an unreachable target lays the chain straight toward it (0 passes), and a
    chain lying on the line through origin and target is first bent into a shallow bow (see
    the module docstring); a chain already solved on entry is left untouched (0 passes).
    Unconstrained, the chain is solved straight on ``positions`` with no allocation; with joint
    limits a preallocated per-thread 64-joint workspace is used (longer chains allocate one),
    plus a few small n-sized temporaries per call.
    Returns :class:`FabrikResult`.
    """
    if isinstance(positions, np.ndarray) and positions.ndim != 1 and positions.dtype == np.float32:
        raise ValueError(
            f"positions: expected a flat packed XYZ buffer (3n,), got shape {positions.shape}; "
            "pass the view positions.reshape(-1) of a C-contiguous (n, 3) array"
        )
    V.array("positions", positions, (None,), writable=True)
    if positions.shape[0] % 3 or positions.shape[0] == 0:
        raise ValueError(
            f"positions: expected packed XYZ of length 3n (n >= 1), got length {positions.shape[0]}; "
            "use positions.reshape(-1) of an (n, 3) array"
        )
    n = positions.shape[0] // 3
    _check_lengths(lengths, n, (None,), values=False)
    V.array("origin", origin, (3,))
    V.array("target", target, (3,))
    it, tol = _check_common(max_iterations, distance_tolerance)
    limited, cone, hinge = _check_limits(cone_limits, hinge_axes, n)
    pos = positions.reshape(n, 3)
    if limited:
        V.no_alias([("positions", positions)], [("lengths", lengths), ("origin", origin), ("target", target),
                                                ("cone_limits", cone), ("hinge_axes", hinge)])
        _check_values(pos, lengths, origin, target)
        i, d2 = K.solve_single(pos, lengths, origin, target, _NO_ROT, False, it, tol, _scratch(), cone, hinge)
    else:
        # the kernel checks values and aliasing before writing anything
        i, d2 = K.solve_chain(pos, lengths, origin, target, it, tol)
        if i < 0:
            _raise_bad(-i)
    return FabrikResult(int(i), float(d2))


def fabrik_solve(positions, rotations, lengths, origin, target, max_iterations=4,
                 distance_tolerance=1e-7, *, cone_limits=None, hinge_axes=None):
    """Solve one chain of joints in place: positions and world rotations.

    positions: float32 (n, 3), root first; rotations: float32 (n, 4) world rotations x, y, z, w.
    After the position pass, bone i's rotation becomes ``delta * rotation`` where ``delta`` is
    the shortest arc from the bone's direction before to its direction after.  The tip joint has
    no bone of its own and keeps its world rotation; a bone of zero length (shorter than 1e-12,
    before or after the solve) keeps its rotation.
    The pre-solve pose is kept in a preallocated per-thread 64-joint scratch (longer chains
    allocate a temporary).
    Other arguments as in :func:`fabrik3d_solve_primitive`.  Returns :class:`FabrikResult`.
    """
    V.array("positions", positions, (None, 3), writable=True)
    n = positions.shape[0]
    if n == 0:
        raise ValueError("positions: the chain needs at least one joint")
    V.array("rotations", rotations, (n, 4), writable=True)
    _check_lengths(lengths, n, (None,), values=False)
    V.array("origin", origin, (3,))
    V.array("target", target, (3,))
    it, tol = _check_common(max_iterations, distance_tolerance)
    limited, cone, hinge = _check_limits(cone_limits, hinge_axes, n)
    if limited:
        V.no_alias([("positions", positions), ("rotations", rotations)],
                   [("lengths", lengths), ("origin", origin), ("target", target), ("cone_limits", cone),
                    ("hinge_axes", hinge)])
        _check_values(positions, lengths, origin, target)
        V.finite("rotations", rotations)
        i, d2 = K.solve_single(positions, lengths, origin, target, rotations, True, it, tol, _scratch(),
                               cone, hinge)
    else:
        # the kernel checks values and aliasing before writing anything
        i, d2 = K.solve_chain_rot(positions, rotations, lengths, origin, target, it, tol, _before(n))
        if i < 0:
            _raise_bad(-i)
    return FabrikResult(int(i), float(d2))


def _batch_outputs(m, iterations, distance_sq):
    if iterations is None:
        iterations = np.zeros(m, np.int32)
    else:
        V.array("iterations", iterations, (m,), np.int32, writable=True)
    if distance_sq is None:
        distance_sq = np.zeros(m, np.float32)
    else:
        V.array("distance_sq", distance_sq, (m,), writable=True)
    return iterations, distance_sq


def fabrik_solve_batch(positions, lengths, origins, targets, max_iterations=4, distance_tolerance=1e-7,
                       *, rotations=None, parallel=False, cone_limits=None, hinge_axes=None,
                       iterations=None, distance_sq=None):
    """Solve m chains of n joints each in one call, in place.

    positions: float32 (m, n, 3); lengths: float32 (n-1,) shared by all chains or (m, n-1);
    origins, targets: float32 (m, 3); rotations: optional float32 (m, n, 4) world rotations,
    updated as in :func:`fabrik_solve`.  Chains advance in lock-step (vectorised across
    chains); each chain stops on its own tolerance, so results are bit-identical to solving the
    chains one by one.  ``parallel=True`` spreads blocks of 256 chains over numba threads, with
    results bit-identical to serial (worth it from a few thousand chains; it costs 1-2 us to
    start).  Joint limits, shared by all chains, as in :func:`fabrik3d_solve_primitive`.
    ``iterations`` (m,) int32 and ``distance_sq`` (m,) float32 may be passed to be filled.
    Returns :class:`FabrikBatchResult`.  Without joint limits the kernels are compiled per
    chain length n: the first batch of a new n in a process loads it from the disk cache
    (a first-ever n compiles for ~3 s; ``meep_ik.warmup(chain_lengths=...)`` does it ahead).
    """
    V.array("positions", positions, (None, None, 3), writable=True)
    m, n = positions.shape[0], positions.shape[1]
    if n == 0:
        raise ValueError("positions: each chain needs at least one joint")
    if isinstance(lengths, np.ndarray) and lengths.ndim == 2:
        _check_lengths(lengths, n, (m, None), values=False)
        lens = lengths
    else:
        _check_lengths(lengths, n, (None,), values=False)
        lens = lengths.reshape(1, n - 1)
    V.array("origins", origins, (m, 3))
    V.array("targets", targets, (m, 3))
    # values in one njit scan (positions, lengths, origins, targets): cheaper than numpy's
    # isfinite reductions, which allocate a temporary per array
    code = K.check_batch(positions, lens, origins, targets)
    if code:
        name, why = _BAD_BATCH[code]
        raise ValueError(f"{name}: {why}")
    if rotations is not None:
        V.array("rotations", rotations, (m, n, 4), writable=True)
        V.finite("rotations", rotations)
    it, tol = _check_common(max_iterations, distance_tolerance)
    limited, cone, hinge = _check_limits(cone_limits, hinge_axes, n)
    iterations, distance_sq = _batch_outputs(m, iterations, distance_sq)
    parallel = _threads.parallel(parallel)
    V.no_alias([("positions", positions), ("rotations", rotations), ("iterations", iterations),
                ("distance_sq", distance_sq)],
               [("lengths", lengths), ("origins", origins), ("targets", targets),
                ("cone_limits", cone if limited else None), ("hinge_axes", hinge if limited else None)])
    do_rot = rotations is not None
    rot = rotations if do_rot else np.zeros((m, 0, 4), np.float32)
    if m and limited:
        kernel = K.solve_batch_limited_parallel if parallel else K.solve_batch_limited
        kernel(positions, lens, origins, targets, rot, do_rot, it, tol, iterations, distance_sq, cone, hinge)
    elif m:
        # compiled once per chain length (the length of the tuple is part of its type)
        _lockstep(parallel, positions, lens, origins, targets, rot, do_rot, it, tol, iterations,
                  distance_sq, n)
    return FabrikBatchResult(iterations, distance_sq)


def fabrik_solve_ragged(positions, lengths, offsets, origins, targets, max_iterations=4,
                        distance_tolerance=1e-7, *, rotations=None, parallel=False,
                        iterations=None, distance_sq=None):
    """Solve m chains of mixed lengths packed end to end, in place.

    positions: float32 (total, 3); chain k owns rows ``offsets[k]:offsets[k+1]``.
    offsets: int64 (m+1,), non-decreasing, ``offsets[0] == 0``, ``offsets[-1] == total``.
    lengths: float32 (total - m,): chain k's n_k - 1 bone lengths, packed in chain order
        (chain k's start at ``offsets[k] - k``).  Every chain needs >= 1 joint: an empty chain
        (``offsets[k] == offsets[k+1]``) raises ValueError.
    origins, targets: float32 (m, 3); rotations: optional float32 (total, 4).
    Same per-chain results as :func:`fabrik_solve` (bit-identical); no joint limits here.
    Chains of a length shared by at least ``RAGGED_LOCKSTEP_MIN`` (64) chains are gathered
    and solved in lock-step by the batch kernels (10,000 x 8 joints: ~16 -> ~1.5 ms), which
    are compiled per chain length as in :func:`fabrik_solve_batch` (a length new to the disk
    cache compiles for a few seconds once: ``meep_ik.warmup(chain_lengths=...)``); the others
    one at a time.  Returns :class:`FabrikBatchResult`.
    """
    V.array("positions", positions, (None, 3), writable=True)
    total = positions.shape[0]
    V.array("offsets", offsets, (None,), np.int64)
    if offsets.shape[0] < 1 or offsets[0] != 0 or offsets[-1] != total or (np.diff(offsets) < 0).any():
        raise ValueError(
            f"offsets: expected a non-decreasing int64 array from 0 to len(positions) = {total}, "
            "one entry per chain start plus the end"
        )
    m = offsets.shape[0] - 1
    n_empty = int((np.diff(offsets) == 0).sum())
    V.array("lengths", lengths, (total - m + n_empty,))
    V.finite("lengths", lengths)
    V.non_negative("lengths", lengths)
    if n_empty:
        raise ValueError("offsets: empty chains are not supported; drop them from offsets")
    V.finite("positions", positions)
    V.array("origins", origins, (m, 3))
    V.array("targets", targets, (m, 3))
    V.finite("origins", origins)
    V.finite("targets", targets)
    if rotations is not None:
        V.array("rotations", rotations, (total, 4), writable=True)
        V.finite("rotations", rotations)
    it, tol = _check_common(max_iterations, distance_tolerance)
    iterations, distance_sq = _batch_outputs(m, iterations, distance_sq)
    parallel = _threads.parallel(parallel)
    V.no_alias([("positions", positions), ("rotations", rotations), ("iterations", iterations),
                ("distance_sq", distance_sq)],
               [("lengths", lengths), ("offsets", offsets), ("origins", origins), ("targets", targets)])
    do_rot = rotations is not None
    rot = rotations if do_rot else _NO_ROT
    sizes = np.diff(offsets)
    rest = np.ones(m, np.bool_)
    # chain lengths with enough chains go through the lock-step batch kernels (the same bits
    # as one at a time: ~40x faster per joint for 8-joint chains); the rest one by one
    for n in np.flatnonzero(np.bincount(sizes) >= RAGGED_LOCKSTEP_MIN).tolist():
        ids = np.flatnonzero(sizes == n)
        rest[ids] = False
        k = ids.shape[0]
        P = np.empty((k, n, 3), np.float32)
        L = np.empty((k, n - 1), np.float32)
        O = np.empty((k, 3), np.float32)
        T = np.empty((k, 3), np.float32)
        Rg = np.empty((k, n, 4) if do_rot else (k, 0, 4), np.float32)
        K.gather_chains(positions, lengths, offsets, origins, targets, rot, do_rot, ids, P, L, O, T, Rg)
        it_g = np.zeros(k, np.int32)
        d2_g = np.zeros(k, np.float32)
        _lockstep(parallel, P, L, O, T, Rg, do_rot, it, tol, it_g, d2_g, n)
        K.scatter_chains(positions, offsets, rot, do_rot, ids, P, Rg, it_g, d2_g, iterations, distance_sq)
    ids = np.flatnonzero(rest)
    if ids.shape[0]:
        kernel = K.solve_ragged_parallel if parallel else K.solve_ragged
        kernel(positions, lengths, offsets, ids, origins, targets, rot, do_rot, it, tol, iterations, distance_sq)
    return FabrikBatchResult(iterations, distance_sq)


def warmup(chain_lengths=()):
    """Compile (or load from the disk cache) every FABRIK kernel on a tiny chain, and the
    unconstrained batch kernels (serial and parallel) for each joint count in
    ``chain_lengths`` (an iterable of ints): those are compiled per chain length."""
    if isinstance(chain_lengths, (str, bytes)) or not hasattr(chain_lengths, "__iter__"):
        raise TypeError(f"chain_lengths: expected an iterable of ints (e.g. (8,)), got "
                        f"{type(chain_lengths).__name__}")
    for n in chain_lengths:
        n = V.integer("chain_lengths", n, minimum=1)
        p = np.zeros((1, n, 3), np.float32)
        p[0, :, 1] = np.arange(n)
        for par in (False, True):
            fabrik_solve_batch(p.copy(), np.ones(n - 1, np.float32), np.zeros((1, 3), np.float32),
                               np.ones((1, 3), np.float32), parallel=par)
    f = np.float32
    pos = np.zeros((1, 3, 3), f)
    pos[0, :, 1] = [0, 1, 2]
    lens = np.ones(2, f)
    o = np.zeros((1, 3), f)
    t = np.array([[1.0, 1.0, 0.0]], f)
    rot = np.tile(np.array([0, 0, 0, 1], f), (1, 3, 1))
    fabrik3d_solve_primitive(pos[0].reshape(-1).copy(), lens, o[0], t[0])
    fabrik3d_solve_primitive(pos[0].reshape(-1).copy(), lens, o[0], t[0], cone_limits=np.full(2, 1.0, f))
    fabrik_solve(pos[0].copy(), rot[0].copy(), lens, o[0], t[0])
    fabrik_solve(pos[0].copy(), rot[0].copy(), lens, o[0], t[0], cone_limits=np.full(2, 1.0, f))
    for par in (False, True):
        fabrik_solve_batch(pos.copy(), lens, o, t, parallel=par)
        fabrik_solve_batch(pos.copy(), lens, o, t, rotations=rot.copy(), parallel=par)
        fabrik_solve_batch(pos.copy(), lens, o, t, parallel=par, cone_limits=np.full(2, 1.0, f))
        fabrik_solve_batch(pos.copy(), lens, o, t, rotations=rot.copy(), parallel=par,
                           cone_limits=np.full(2, 1.0, f))
        off = np.array([0, 3], np.int64)
        fabrik_solve_ragged(pos[0].copy(), lens, off, o, t, parallel=par)
        fabrik_solve_ragged(pos[0].copy(), lens, off, o, t, rotations=rot[0].copy(), parallel=par)
