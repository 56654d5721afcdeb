"""FABRIK kernels (njit only; the public wrappers in ``meep_ik.fabrik`` validate input).

Layout.  Every solve, single or batched, runs on a *workspace* ``W`` of shape
``(rows(n), bs)`` float32 holding ``bs`` chains of ``n`` joints in struct-of-arrays form, one
column per chain:

    rows [0, n)        x of joint j           rows [3n, 4n-1)  length of bone j (j -> j+1)
    rows [n, 2n)       y of joint j           row  B = 4n-1 +  0..2 origin, 3..5 target,
    rows [2n, 3n)      z of joint j                            6..8 unit fallback direction,
                                                               9 active flag, 10..12 root ref.

The inner loops run over chains (columns), so chains of one length advance in lock-step and
LLVM vectorises the passes (measured ~20x faster than a loop over chains).  A single chain is
the same code with ``bs == 1``: batch results are bit-identical to a loop of single solves, and
a parallel batch (blocks of chains on threads, each block with its own workspace) is
bit-identical to a serial one.  Arithmetic in the passes is float32 on purpose: it vectorises
twice as wide, and each pass re-imposes every bone length exactly, so rounding does not pile up.
"""
import math

import numpy as np
from numba import prange

from ._jit import jit, jit_parallel
from .quat import q_from_unit_vectors, q_mul, q_normalize, v_normalize, v_dot, v_any_perpendicular

F0 = np.float32(0.0)
F1 = np.float32(1.0)
# A joint-to-joint vector shorter than sqrt(TINY2) has no usable direction; the pass then
# steps along the chain's fallback direction instead of dividing by ~0.
TINY2 = np.float32(1e-30)
EXTRA_ROWS = 13
BLOCK = 256  # chains per workspace block: a block's workspace stays in L1/L2 over all iterations


@jit
def workspace_rows(n):
    return 4 * n - 1 + EXTRA_ROWS


@jit
def load_chain(W, col, pos, lengths, origin, target):
    """Copy one chain (``pos`` (n, 3), ``lengths`` (n-1,)) into column ``col`` of ``W``."""
    n = pos.shape[0]
    B = 4 * n - 1
    for j in range(n):
        W[j, col] = pos[j, 0]
        W[n + j, col] = pos[j, 1]
        W[2 * n + j, col] = pos[j, 2]
    total = F0
    for j in range(n - 1):
        W[3 * n + j, col] = lengths[j]
        total += lengths[j]
    for k in range(3):
        W[B + k, col] = origin[k]
        W[B + 3 + k, col] = target[k]
    dx = np.float32(target[0] - origin[0])
    dy = np.float32(target[1] - origin[1])
    dz = np.float32(target[2] - origin[2])
    ux, uy, uz = v_normalize(dx, dy, dz, F0, F1, F0)
    W[B + 6, col] = ux
    W[B + 7, col] = uy
    W[B + 8, col] = uz
    # Reference direction of the root bone for the root cone limit: its starting direction.
    if n > 1:
        rx, ry, rz = v_normalize(
            W[1, col] - W[0, col], W[n + 1, col] - W[n, col], W[2 * n + 1, col] - W[2 * n, col], ux, uy, uz
        )
    else:
        rx, ry, rz = ux, uy, uz
    W[B + 10, col] = rx
    W[B + 11, col] = ry
    W[B + 12, col] = rz
    return total


@jit
def tip_distance_sq(W, n, col):
    B = 4 * n - 1
    dx = W[n - 1, col] - W[B + 3, col]
    dy = W[2 * n - 1, col] - W[B + 4, col]
    dz = W[3 * n - 1, col] - W[B + 5, col]
    return dx * dx + dy * dy + dz * dz


@jit
def prepare(W, n, cnt, totals, tol, iters, straighten):
    """Per chain: straighten unreachable targets, mark chains already solved as inactive.

    Returns the number of chains left to iterate.
    """
    B = 4 * n - 1
    nact = 0
    for c in range(cnt):
        iters[c] = 0
        dx = W[B + 3, c] - W[B, c]
        dy = W[B + 4, c] - W[B + 1, c]
        dz = W[B + 5, c] - W[B + 2, c]
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        if straighten and dist > totals[c]:
            # Unreachable: lay the chain straight from the origin toward the target.
            ux, uy, uz = W[B + 6, c], W[B + 7, c], W[B + 8, c]
            px, py, pz = W[B, c], W[B + 1, c], W[B + 2, c]
            W[0, c], W[n, c], W[2 * n, c] = px, py, pz
            for j in range(n - 1):
                L = W[3 * n + j, c]
                px, py, pz = px + ux * L, py + uy * L, pz + uz * L
                W[j + 1, c], W[n + j + 1, c], W[2 * n + j + 1, c] = px, py, pz
            W[B + 9, c] = F0
        elif (
            W[0, c] == W[B, c] and W[n, c] == W[B + 1, c] and W[2 * n, c] == W[B + 2, c]
            and tip_distance_sq(W, n, c) <= tol
        ):
            W[B + 9, c] = F0  # root pinned and tip on target already: nothing to do
        else:
            W[B + 9, c] = F1
            nact += 1
    return nact


@jit
def lockstep(W, n, cnt, max_iter, tol, iters):
    """Unconstrained FABRIK on the first ``cnt`` columns of ``W``; ``iters`` (cnt,) int32 out."""
    B = 4 * n - 1
    totals = np.zeros(cnt, np.float32)
    for c in range(cnt):
        for j in range(n - 1):
            totals[c] += W[3 * n + j, c]
    nact = prepare(W, n, cnt, totals, tol, iters, True)
    act = W[B + 9]
    ox, oy, oz = W[B], W[B + 1], W[B + 2]
    tx, ty, tz = W[B + 3], W[B + 4], W[B + 5]
    ux, uy, uz = W[B + 6], W[B + 7], W[B + 8]
    for it in range(max_iter):
        if nact == 0:
            break
        # Backward pass: tip onto the target, then each joint toward its child at bone length.
        X, Y, Z = W[n - 1], W[2 * n - 1], W[3 * n - 1]
        for c in range(cnt):
            a = act[c] > F0
            X[c] = tx[c] if a else X[c]
            Y[c] = ty[c] if a else Y[c]
            Z[c] = tz[c] if a else Z[c]
        for j in range(n - 2, -1, -1):
            X, Y, Z = W[j], W[n + j], W[2 * n + j]
            Xn, Yn, Zn = W[j + 1], W[n + j + 1], W[2 * n + j + 1]
            L = W[3 * n + j]
            for c in range(cnt):
                dx = X[c] - Xn[c]
                dy = Y[c] - Yn[c]
                dz = Z[c] - Zn[c]
                d2 = dx * dx + dy * dy + dz * dz
                ok = d2 > TINY2
                s = L[c] / np.sqrt(d2 if ok else F1)
                # coincident joints: step from the child back toward the origin
                nx = Xn[c] + (dx * s if ok else -ux[c] * L[c])
                ny = Yn[c] + (dy * s if ok else -uy[c] * L[c])
                nz = Zn[c] + (dz * s if ok else -uz[c] * L[c])
                a = act[c] > F0
                X[c] = nx if a else X[c]
                Y[c] = ny if a else Y[c]
                Z[c] = nz if a else Z[c]
        # Forward pass: root pinned on the origin, each joint toward its old spot at bone length.
        X, Y, Z = W[0], W[n], W[2 * n]
        for c in range(cnt):
            a = act[c] > F0
            X[c] = ox[c] if a else X[c]
            Y[c] = oy[c] if a else Y[c]
            Z[c] = oz[c] if a else Z[c]
        for j in range(n - 1):
            X, Y, Z = W[j], W[n + j], W[2 * n + j]
            Xn, Yn, Zn = W[j + 1], W[n + j + 1], W[2 * n + j + 1]
            L = W[3 * n + j]
            for c in range(cnt):
                dx = Xn[c] - X[c]
                dy = Yn[c] - Y[c]
                dz = Zn[c] - Z[c]
                d2 = dx * dx + dy * dy + dz * dz
                ok = d2 > TINY2
                s = L[c] / np.sqrt(d2 if ok else F1)
                nx = X[c] + (dx * s if ok else ux[c] * L[c])
                ny = Y[c] + (dy * s if ok else uy[c] * L[c])
                nz = Z[c] + (dz * s if ok else uz[c] * L[c])
                a = act[c] > F0
                Xn[c] = nx if a else Xn[c]
                Yn[c] = ny if a else Yn[c]
                Zn[c] = nz if a else Zn[c]
        nact = 0
        for c in range(cnt):
            if act[c] > F0:
                iters[c] = it + 1
                if tip_distance_sq(W, n, c) <= tol:
                    act[c] = F0
                else:
                    nact += 1


# ---------------------------------------------------------------- joint limits (opt-in)

@jit
def constrain_dir(dx, dy, dz, rx, ry, rz, cone, hx, hy, hz):
    """Bend the unit direction d so that it obeys a hinge and a cone relative to reference r.

    Hinge (h non-zero, unit): d is projected into the plane perpendicular to h.  Cone
    (cone < pi): the angle between d and r (r projected into the hinge plane when there is a
    hinge) is clamped to ``cone``, turning d toward r inside the plane they span.  float64.
    """
    if hx * hx + hy * hy + hz * hz > 0.0:
        px, py, pz = v_any_perpendicular(hx, hy, hz)
        k = v_dot(rx, ry, rz, hx, hy, hz)
        rx, ry, rz = v_normalize(rx - k * hx, ry - k * hy, rz - k * hz, px, py, pz)
        k = v_dot(dx, dy, dz, hx, hy, hz)
        dx, dy, dz = v_normalize(dx - k * hx, dy - k * hy, dz - k * hz, rx, ry, rz)
    if cone < math.pi:
        cosang = v_dot(dx, dy, dz, rx, ry, rz)
        cmax = math.cos(cone)
        if cosang < cmax:
            if hx * hx + hy * hy + hz * hz > 0.0:
                # in the hinge plane the only way to turn is about h
                fx, fy, fz = hy * rz - hz * ry, hz * rx - hx * rz, hx * ry - hy * rx
            else:
                fx, fy, fz = v_any_perpendicular(rx, ry, rz)
            qx, qy, qz = v_normalize(dx - cosang * rx, dy - cosang * ry, dz - cosang * rz, fx, fy, fz)
            smax = math.sin(cone)
            dx, dy, dz = rx * cmax + qx * smax, ry * cmax + qy * smax, rz * cmax + qz * smax
    return dx, dy, dz


@jit
def _place(W, n, c, j_from, j_to, dx, dy, dz, L):
    """Put joint ``j_to`` at ``joint[j_from] + d * L`` (float64 math, float32 store)."""
    W[j_to, c] = np.float32(W[j_from, c] + dx * L)
    W[n + j_to, c] = np.float32(W[n + j_from, c] + dy * L)
    W[2 * n + j_to, c] = np.float32(W[2 * n + j_from, c] + dz * L)


@jit
def _bone_dir(W, n, c, j0, j1, fx, fy, fz):
    """Unit float64 direction from joint j0 to joint j1 (fallback f when they coincide)."""
    return v_normalize(
        np.float64(W[j1, c]) - W[j0, c],
        np.float64(W[n + j1, c]) - W[n + j0, c],
        np.float64(W[2 * n + j1, c]) - W[2 * n + j0, c],
        fx, fy, fz,
    )


@jit
def lockstep_limited(W, n, cnt, max_iter, tol, iters, cone, hinge):
    """FABRIK with per-bone cone limits ``cone`` (n-1,) and hinge axes ``hinge`` (n-1, 3).

    Limits are enforced inside both passes at every iteration; the forward pass, which places
    the final positions, enforces them last.  No straight-line shortcut (a straight chain may
    break the limits).  Chains run one after another (the limit logic does not vectorise).
    """
    B = 4 * n - 1
    totals = np.zeros(cnt, np.float32)
    nact = prepare(W, n, cnt, totals, tol, iters, False)
    for c in range(cnt):
        if W[B + 9, c] == F0:
            continue
        ux, uy, uz = np.float64(W[B + 6, c]), np.float64(W[B + 7, c]), np.float64(W[B + 8, c])
        r0x, r0y, r0z = np.float64(W[B + 10, c]), np.float64(W[B + 11, c]), np.float64(W[B + 12, c])
        for it in range(max_iter):
            # backward: tip on target; bone j's direction is limited relative to bone j+1
            W[n - 1, c], W[2 * n - 1, c], W[3 * n - 1, c] = W[B + 3, c], W[B + 4, c], W[B + 5, c]
            ex, ey, ez = r0x, r0y, r0z
            for j in range(n - 2, -1, -1):
                dx, dy, dz = _bone_dir(W, n, c, j, j + 1, ux, uy, uz)
                if j < n - 2:
                    dx, dy, dz = constrain_dir(dx, dy, dz, ex, ey, ez, cone[j + 1], 0.0, 0.0, 0.0)
                if j == 0:
                    dx, dy, dz = constrain_dir(dx, dy, dz, r0x, r0y, r0z, cone[0], 0.0, 0.0, 0.0)
                dx, dy, dz = constrain_dir(dx, dy, dz, dx, dy, dz, math.pi,
                                           hinge[j, 0], hinge[j, 1], hinge[j, 2])
                _place(W, n, c, j + 1, j, -dx, -dy, -dz, np.float64(W[3 * n + j, c]))
                ex, ey, ez = dx, dy, dz
            # forward: root on origin; bone i limited relative to bone i-1 (bone 0: root ref)
            W[0, c], W[n, c], W[2 * n, c] = W[B, c], W[B + 1, c], W[B + 2, c]
            px, py, pz = r0x, r0y, r0z
            for i in range(n - 1):
                dx, dy, dz = _bone_dir(W, n, c, i, i + 1, px, py, pz)
                dx, dy, dz = constrain_dir(dx, dy, dz, px, py, pz, cone[i],
                                           hinge[i, 0], hinge[i, 1], hinge[i, 2])
                _place(W, n, c, i, i + 1, dx, dy, dz, np.float64(W[3 * n + i, c]))
                px, py, pz = dx, dy, dz
            iters[c] = it + 1
            if tip_distance_sq(W, n, c) <= tol:
                break
        W[B + 9, c] = F0
    return nact


# ---------------------------------------------------------------- unload + rotations

@jit
def unload_chain(W, col, pos, rot, do_rot):
    """Write column ``col`` back into ``pos`` (n, 3); with ``do_rot`` update ``rot`` (n, 4).

    Per bone i: delta = shortest arc from its direction before (``pos``) to after (``W``),
    world rotation <- delta * rotation.  The tip joint has no bone: its rotation is left as is.
    A bone of zero length before or after has no direction and keeps its rotation.
    """
    n = pos.shape[0]
    if do_rot:
        for i in range(n - 1):
            bx = np.float64(pos[i + 1, 0]) - pos[i, 0]
            by = np.float64(pos[i + 1, 1]) - pos[i, 1]
            bz = np.float64(pos[i + 1, 2]) - pos[i, 2]
            ax = np.float64(W[i + 1, col]) - W[i, col]
            ay = np.float64(W[n + i + 1, col]) - W[n + i, col]
            az = np.float64(W[2 * n + i + 1, col]) - W[2 * n + i, col]
            lb = bx * bx + by * by + bz * bz
            la = ax * ax + ay * ay + az * az
            if lb <= 1e-24 or la <= 1e-24:
                continue
            ib, ia = 1.0 / math.sqrt(lb), 1.0 / math.sqrt(la)
            qx, qy, qz, qw = q_from_unit_vectors(bx * ib, by * ib, bz * ib, ax * ia, ay * ia, az * ia)
            rx, ry, rz, rw = q_normalize(*q_mul(qx, qy, qz, qw, np.float64(rot[i, 0]), np.float64(rot[i, 1]),
                                                np.float64(rot[i, 2]), np.float64(rot[i, 3])))
            rot[i, 0], rot[i, 1], rot[i, 2], rot[i, 3] = rx, ry, rz, rw
    for j in range(n):
        pos[j, 0] = W[j, col]
        pos[j, 1] = W[n + j, col]
        pos[j, 2] = W[2 * n + j, col]


# ---------------------------------------------------------------- entry points

@jit
def solve_block(W, pos, lengths, origins, targets, rot, do_rot, c0, cnt, max_iter, tol,
                iters, dist2, limited, cone, hinge):
    """Solve chains c0 .. c0+cnt of the batch arrays with workspace ``W`` (rows, >= cnt).

    ``pos`` (m, n, 3); ``lengths`` (1 or m, n-1); ``origins``/``targets`` (m, 3);
    ``rot`` (m, n, 4) when ``do_rot``; ``iters`` (m,) int32 and ``dist2`` (m,) float32 out.
    """
    n = pos.shape[1]
    shared = lengths.shape[0] == 1
    for k in range(cnt):
        c = c0 + k
        load_chain(W, k, pos[c], lengths[0] if shared else lengths[c], origins[c], targets[c])
    it = iters[c0:c0 + cnt]
    if limited:
        lockstep_limited(W, n, cnt, max_iter, tol, it, cone, hinge)
    else:
        lockstep(W, n, cnt, max_iter, tol, it)
    for k in range(cnt):
        c = c0 + k
        dist2[c] = tip_distance_sq(W, n, k)
        unload_chain(W, k, pos[c], rot[c], do_rot)


@jit
def solve_single(pos, lengths, origin, target, rot, do_rot, max_iter, tol, scratch, limited, cone, hinge):
    """One chain, ``pos`` (n, 3).  ``scratch`` (rows(64), 1) float32 is used when n <= 64."""
    n = pos.shape[0]
    rows = workspace_rows(n)
    W = scratch[:rows] if rows <= scratch.shape[0] else np.empty((rows, 1), np.float32)
    iters = np.zeros(1, np.int32)
    dist2 = np.zeros(1, np.float32)
    solve_block(W, pos.reshape((1, n, 3)), lengths.reshape((1, n - 1)), origin.reshape((1, 3)),
                target.reshape((1, 3)), rot.reshape((1, rot.shape[0], 4)), do_rot, 0, 1, max_iter, tol,
                iters, dist2, limited, cone, hinge)
    return iters[0], dist2[0]


@jit
def solve_batch(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2, limited, cone, hinge):
    """Chains of one length, serial, in blocks of BLOCK chains."""
    m, n = pos.shape[0], pos.shape[1]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((workspace_rows(n), min(m, BLOCK)), np.float32)
    for b in range(nb):
        c0 = b * BLOCK
        solve_block(W, pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                    max_iter, tol, iters, dist2, limited, cone, hinge)


@jit_parallel
def solve_batch_parallel(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2,
                         limited, cone, hinge):
    """As ``solve_batch`` with blocks on threads; each block owns its workspace slice."""
    m, n = pos.shape[0], pos.shape[1]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((nb, workspace_rows(n), BLOCK), np.float32)
    for b in prange(nb):
        c0 = b * BLOCK
        solve_block(W[b], pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                    max_iter, tol, iters, dist2, limited, cone, hinge)


@jit
def _solve_ragged_chain(k, pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2):
    s, e = offsets[k], offsets[k + 1]
    n = e - s
    if n == 0:
        iters[k] = 0
        dist2[k] = 0.0
        return
    W = np.empty((workspace_rows(n), 1), np.float32)
    ls = s - k
    it = np.zeros(1, np.int32)
    d2 = np.zeros(1, np.float32)
    cone = np.empty(0, np.float32)
    hinge = np.empty((0, 3), np.float32)
    solve_block(W, pos[s:e].reshape((1, n, 3)), lengths[ls:ls + n - 1].reshape((1, n - 1)),
                origins[k:k + 1], targets[k:k + 1], rot[s:e].reshape((1, rot[s:e].shape[0], 4)) if do_rot
                else rot.reshape((1, rot.shape[0], 4)),
                do_rot, 0, 1, max_iter, tol, it, d2, False, cone, hinge)
    iters[k] = it[0]
    dist2[k] = d2[0]


@jit
def solve_ragged(pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2):
    """Chains of mixed lengths packed in ``pos`` (total, 3); chain k is offsets[k]:offsets[k+1]."""
    for k in range(offsets.shape[0] - 1):
        _solve_ragged_chain(k, pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2)


@jit_parallel
def solve_ragged_parallel(pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2):
    for k in prange(offsets.shape[0] - 1):
        _solve_ragged_chain(k, pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2)
