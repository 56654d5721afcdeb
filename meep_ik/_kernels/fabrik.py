"""FABRIK kernels (njit only; the public wrappers in ``meep_ik.fabrik`` validate input).

Layout.  Every batched solve, and a single chain with joint limits, runs on a *workspace*
``W`` of shape ``(rows(n), bs)`` float32 holding up to ``bs`` chains of ``n`` joints in
struct-of-arrays form, one column per chain:

    rows [0, n)      x of joint j        rows [3n, 4n-1)  length of bone j (joint j -> j+1)
    rows [n, 2n)     y of joint j        row B = 4n-1, then B+0..2 origin, B+3..5 target,
    rows [2n, 3n)    z of joint j        B+6..8 unit fallback direction, B+9 flag (1 active,
                                         0 done, -1 finishing in this pass), B+10..12 root
                                         reference direction (joint-limit path only),
                                         B+13 chain length

The inner loops run over chains (columns), so chains of one length advance in lock-step and
LLVM vectorises the passes (measured ~20x faster than a loop over chains).  Chains that are
done (converged, straightened, already solved) get flag 0 and a copy of their joints in the
block's *done store* at that moment (``done`` (cnt, 3n) float32 for a block of cnt chains, one
row per done chain in the order they finished, joints as in ``pos``; ``dcol`` (cnt + 1,) int64:
``dcol[0]`` the count,
``dcol[1 + q]`` row q's column).  The passes then run on every column without masks (a
masked pass cost 30% more: 0.61 vs 0.44 ns per chain-step) and the unload writes a done
chain from its copy, so what the passes do to it afterwards never reaches the caller.  An unconstrained
single chain runs in ``solve_chain``, a scalar kernel straight on its (n, 3) rows whose float32
operations are exactly those of the lock-step path; with joint limits a single chain is the
workspace path with one column.  Either way batch results are bit-identical to a loop of single
solves, and a parallel batch (blocks of chains on threads, each block with its own workspace)
is bit-identical to a serial one.  Arithmetic in the unconstrained passes is float32 on purpose:
it vectorises twice as wide, and every pass re-imposes each bone length, so rounding does not
pile up.  The joint-limit path (``lockstep_limited``) computes in float64 and stores float32.

The unconstrained batch path is compiled once per chain length (``tok``) and addresses its
workspace flat, ``F[r * S + c]`` (see ``S`` below); every entry point runs with denormals
flushed to zero (``flush_denormals``), so all paths round alike.
"""
import math

import numpy as np
from numba import prange

from ._jit import jit, jit_inline, jit_parallel
from ._llvm import flush_denormals, restore_fp_mode, select, transpose8
from .quat import q_from_unit_vectors, q_mul, q_normalize, v_normalize, v_dot, v_any_perpendicular

F0 = np.float32(0.0)
F1 = np.float32(1.0)
F2 = np.float32(2.0)
# A joint-to-joint vector shorter than sqrt(TINY2) has no usable direction; the pass then
# steps along the chain's fallback direction instead of dividing by ~0.
TINY2 = np.float32(1e-30)
# A chain already on its target is left alone only if its bones have their lengths (rtol).
LEN_RTOL = np.float32(1e-5)
EXTRA_ROWS = 14   # rows B .. B+13
BLOCK = 256  # chains per workspace block: a block's workspace stays in L1/L2 over all iterations
# The unconstrained lock-step path keeps every block's workspace rows S floats apart and is
# compiled per chain length (``tok``, a tuple of n zeros: its length is part of its type).
# With both known at compile time every row address in a pass is a constant offset from the
# workspace, so LLVM vectorises the passes with no runtime alias checks or row views: measured
# 0.46 -> 0.40 ns per chain and bone at 8 joints.  S is not a power of two: with rows 1 KiB
# apart, every fourth row shared its address bits 0-11 with the others, and loads stalled on
# unrelated stores (4K aliasing); 16 floats of padding made the whole 10k x 8 solve 5% faster.
S = BLOCK + 16
# A chain whose joints all lie on the line through its origin and target (a straight rest
# pose aimed through the target, coincident joints on the origin) stays on that line in
# every pass, so FABRIK cannot bend it: a reachable target was missed by up to its distance
# from the reach sphere whatever the passes.  Such a chain (each joint within sqrt(LINE2) =
# 1e-6 rad of the line, seen from the origin) is first bent into a shallow bow: interior
# joint j moves c * min(length to j, length past j) toward a fixed perpendicular of the
# line, c = min(BOW, sqrt(1 - (D / total)^2)) for a target D from the origin: the bow a
# chain spanning D needs, so a straight chain with its target at (or just inside) full
# reach is bent by as little (a fixed 0.1 bow took it from 1 pass to 4+ there; review).
# Chains farther off the line are not stuck, only slow near it (FABRIK's own behaviour:
# tens of passes at 1e-6 .. 1e-4 rad).
LINE2 = np.float32(1e-12)
BOW = np.float32(0.1)


@jit
def workspace_rows(n):
    return 4 * n - 1 + EXTRA_ROWS


@jit
def keep_done(W, n, k, done, dcol):
    """Copy chain k's joints to the next row of the done store (``done``, ``dcol``: see the
    module doc): called when the chain is done, before any later pass moves its column.
    One row per chain, in ``pos`` order: two cache lines written, and the unload copies it
    out whole (a copy into 3n more workspace rows cost 3n lines each way, ~15% of a solve
    where a third of the chains finished early)."""
    q = dcol[0]
    for j in range(n):
        done[q, 3 * j] = W[j, k]
        done[q, 3 * j + 1] = W[n + j, k]
        done[q, 3 * j + 2] = W[2 * n + j, k]
    dcol[1 + q] = k
    dcol[0] = q + 1


@jit_inline
def value_row(v, n):
    """The workspace row of value v of a chain's (n, 3) joints, flattened (v = 3 j + d)."""
    return (v % 3) * n + v // 3


@jit_inline
def value_rows8(t, n, ws, k):
    """Flat workspace offsets of values t .. t+7 of columns k .. k+7 (``transpose8`` rows)."""
    return (value_row(t, n) * ws + k, value_row(t + 1, n) * ws + k, value_row(t + 2, n) * ws + k,
            value_row(t + 3, n) * ws + k, value_row(t + 4, n) * ws + k, value_row(t + 5, n) * ws + k,
            value_row(t + 6, n) * ws + k, value_row(t + 7, n) * ws + k)


@jit_inline
def chain_rows8(b, V3, t):
    """Flat ``pos`` offsets of value t of eight consecutive chains, the first at b."""
    return (b + t, b + V3 + t, b + 2 * V3 + t, b + 3 * V3 + t, b + 4 * V3 + t, b + 5 * V3 + t,
            b + 6 * V3 + t, b + 7 * V3 + t)


@jit
def load_block(W, pos, lengths, origins, targets, c0, cnt, with_ref):
    """Transpose chains c0 .. c0+cnt of ``pos`` (m, n, 3) into the first cnt columns of W and
    fill the per-chain rows (lengths, origin, target, fallback direction, total length, and
    with ``with_ref`` the root reference).  Row-wise loops: each vectorises (one loop over chains writing 13 rows at
    once did not)."""
    n = pos.shape[1]
    B = 4 * n - 1
    # eight chains at a time, as 8 x 8 blocks transposed in registers (``transpose8``)
    P, Wf, ws, V3 = pos.reshape(pos.size), W.reshape(W.size), W.shape[1], 3 * n
    full = V3 // 8 * 8
    k = 0
    while k + 8 <= cnt:
        b = (c0 + k) * V3
        for t in range(0, full, 8):
            transpose8(P, chain_rows8(b, V3, t), Wf, value_rows8(t, n, ws, k))
        for v in range(full, V3):
            r = value_row(v, n)
            for q in range(8):
                W[r, k + q] = P[b + q * V3 + v]
        k += 8
    for q in range(k, cnt):
        for j in range(n):
            W[j, q], W[n + j, q], W[2 * n + j, q] = pos[c0 + q, j, 0], pos[c0 + q, j, 1], pos[c0 + q, j, 2]
    T = W[B + 13]
    for k in range(cnt):
        T[k] = F0
    for j in range(n - 1):
        Lr = W[3 * n + j]
        if lengths.shape[0] == 1:
            v = lengths[0, j]
            for k in range(cnt):
                Lr[k] = v
        else:
            for k in range(cnt):
                Lr[k] = lengths[c0 + k, j]
        for k in range(cnt):
            T[k] += Lr[k]   # summed in bone order: same bits in every path
    for d in range(3):
        Or, Tr = W[B + d], W[B + 3 + d]
        for k in range(cnt):
            Or[k] = origins[c0 + k, d]
            Tr[k] = targets[c0 + k, d]
    OX, OY, OZ, TX, TY, TZ = W[B], W[B + 1], W[B + 2], W[B + 3], W[B + 4], W[B + 5]
    UX, UY, UZ = W[B + 6], W[B + 7], W[B + 8]
    for k in range(cnt):
        dx, dy, dz = TX[k] - OX[k], TY[k] - OY[k], TZ[k] - OZ[k]
        d2 = dx * dx + dy * dy + dz * dz
        ok = d2 > TINY2
        inv = F1 / np.sqrt(select(ok, d2, F1))
        UX[k] = select(ok, dx * inv, F0)
        UY[k] = select(ok, dy * inv, F1)   # target on the origin: +Y
        UZ[k] = select(ok, dz * inv, F0)
    # root reference for the root cone limit: bone 0's direction before the solve (only the
    # joint-limit path reads it)
    if not with_ref:
        return
    RX, RY, RZ = W[B + 10], W[B + 11], W[B + 12]
    if n > 1:
        X0, X1, Y0, Y1, Z0, Z1 = W[0], W[1], W[n], W[n + 1], W[2 * n], W[2 * n + 1]
        for k in range(cnt):
            ex, ey, ez = X1[k] - X0[k], Y1[k] - Y0[k], Z1[k] - Z0[k]
            e2 = ex * ex + ey * ey + ez * ez
            ok = e2 > TINY2
            inv = F1 / np.sqrt(select(ok, e2, F1))
            RX[k] = select(ok, ex * inv, UX[k])
            RY[k] = select(ok, ey * inv, UY[k])
            RZ[k] = select(ok, ez * inv, UZ[k])
    else:
        for k in range(cnt):
            RX[k], RY[k], RZ[k] = UX[k], UY[k], UZ[k]


@jit
def tip_distance_sq(W, n, col):
    B = 4 * n - 1
    dx = W[n - 1, col] - W[B + 3, col]
    dy = W[2 * n - 1, col] - W[B + 4, col]
    dz = W[3 * n - 1, col] - W[B + 5, col]
    return dx * dx + dy * dy + dz * dz


@jit
def bones_kept(W, n, k):
    """Whether every bone of chain k has its length to ``LEN_RTOL`` (float32, bone order)."""
    for j in range(n - 1):
        dx = W[j + 1, k] - W[j, k]
        dy = W[n + j + 1, k] - W[n + j, k]
        dz = W[2 * n + j + 1, k] - W[2 * n + j, k]
        L = W[3 * n + j, k]
        if abs(np.sqrt(dx * dx + dy * dy + dz * dz) - L) > LEN_RTOL * L:
            return False
    return True


@jit
def bow_if_on_line(X, Y, Z, Ls, ox, oy, oz, ux, uy, uz, tx, ty, tz):
    """Bend a chain (joints ``X[j], Y[j], Z[j]``, bones ``Ls``) that lies on the line from
    the origin along the unit ``u`` into a bow (see ``LINE2``); returns whether it did.  One
    helper for the lock-step and the single-chain paths: the same bits in both."""
    n = X.shape[0]
    for j in range(n - 1, -1, -1):          # the tip first: the chains that pass are rare
        vx, vy, vz = X[j] - ox, Y[j] - oy, Z[j] - oz
        cx = vy * uz - vz * uy
        cy = vz * ux - vx * uz
        cz = vx * uy - vy * ux
        if cx * cx + cy * cy + cz * cz > LINE2 * (vx * vx + vy * vy + vz * vz):
            return False
    px, py, pz = v_any_perpendicular(ux, uy, uz)
    px, py, pz = np.float32(px), np.float32(py), np.float32(pz)
    total = F0
    for j in range(n - 1):
        total += Ls[j]
    dx, dy, dz = tx - ox, ty - oy, tz - oz
    f = np.sqrt(dx * dx + dy * dy + dz * dz) / select(total > F0, total, F1)
    c = min(BOW, np.sqrt(max(F1 - f * f, F0)))
    a = F0
    for j in range(1, n - 1):
        a += Ls[j - 1]
        s = c * min(a, total - a)
        X[j] = X[j] + px * s
        Y[j] = Y[j] + py * s
        Z[j] = Z[j] + pz * s
    return True


@jit
def bow_column(W, n, k):
    """``bow_if_on_line`` on chain k of the workspace."""
    B = 4 * n - 1
    return bow_if_on_line(W[0:n, k], W[n:2 * n, k], W[2 * n:3 * n, k], W[3 * n:4 * n - 1, k],
                          W[B, k], W[B + 1, k], W[B + 2, k], W[B + 6, k], W[B + 7, k], W[B + 8, k],
                          W[B + 3, k], W[B + 4, k], W[B + 5, k])


@jit
def straighten(W, n, k):
    """Lay chain k in a straight line from its origin along its fallback direction."""
    B = 4 * n - 1
    ux, uy, uz = W[B + 6, k], W[B + 7, k], W[B + 8, k]
    px, py, pz = W[B, k], W[B + 1, k], W[B + 2, k]
    W[0, k], W[n, k], W[2 * n, k] = px, py, pz
    for j in range(n - 1):
        L = W[3 * n + j, k]
        px, py, pz = px + ux * L, py + uy * L, pz + uz * L
        W[j + 1, k], W[n + j + 1, k], W[2 * n + j + 1, k] = px, py, pz


@jit
def prepare(W, n, cnt, tol, allow_straight, done, dcol):
    """Set the flag row (1 = iterate, 0 = done) and straighten unreachable chains.

    Done before any pass: an unreachable target (when ``allow_straight``) or a chain whose root
    already sits on the origin with its tip within tolerance and every bone at its length
    (``bones_kept``).  Returns the count to iterate.  One vectorised loop finds the
    candidates; only they go through the per-chain work.  Without joint limits
    (``allow_straight``) a chain to iterate that lies on its target line is bent first
    (``bow_if_on_line``; candidates: the tip on that line, the test's last step).
    """
    B = 4 * n - 1
    OX, OY, OZ, TX, TY, TZ = W[B], W[B + 1], W[B + 2], W[B + 3], W[B + 4], W[B + 5]
    X0, Y0, Z0, XT, YT, ZT = W[0], W[n], W[2 * n], W[n - 1], W[2 * n - 1], W[3 * n - 1]
    UX, UY, UZ = W[B + 6], W[B + 7], W[B + 8]
    TOT, FL = W[B + 13], W[B + 9]
    bow = allow_straight and n >= 3          # (a bow might break joint limits: not there)
    special = 0
    for k in range(cnt):
        dx, dy, dz = TX[k] - OX[k], TY[k] - OY[k], TZ[k] - OZ[k]
        far = (np.sqrt(dx * dx + dy * dy + dz * dz) > TOT[k]) & allow_straight
        pinned = (X0[k] == OX[k]) & (Y0[k] == OY[k]) & (Z0[k] == OZ[k])
        ex, ey, ez = XT[k] - TX[k], YT[k] - TY[k], ZT[k] - TZ[k]     # as tip_distance_sq
        near = ex * ex + ey * ey + ez * ez <= tol
        vx, vy, vz = XT[k] - OX[k], YT[k] - OY[k], ZT[k] - OZ[k]     # as bow_if_on_line
        cx = vy * UZ[k] - vz * UY[k]
        cy = vz * UX[k] - vx * UZ[k]
        cz = vx * UY[k] - vy * UX[k]
        line = (cx * cx + cy * cy + cz * cz <= LINE2 * (vx * vx + vy * vy + vz * vz)) & bow
        cand = far | (pinned & near)
        FL[k] = select(cand, F0, select(line, F2, F1))
        special += select(cand | line, 1, 0)
    nact = cnt - special
    if special:
        for k in range(cnt):
            f = FL[k]
            if f == F1:
                continue
            if f == F2:                      # tip on the target line: maybe the whole chain
                bow_column(W, n, k)
                FL[k] = F1
                nact += 1
                continue
            dx, dy, dz = TX[k] - OX[k], TY[k] - OY[k], TZ[k] - OZ[k]
            if allow_straight and np.sqrt(dx * dx + dy * dy + dz * dz) > TOT[k]:
                straighten(W, n, k)
                keep_done(W, n, k, done, dcol)
            elif bones_kept(W, n, k):
                keep_done(W, n, k, done, dcol)
            else:
                if bow:
                    bow_column(W, n, k)
                FL[k] = F1
                nact += 1
    return nact


@jit
def backward_pass(F, tok, cnt):
    """Tip onto the target, then each joint toward its child at bone length (every column).

    ``F`` is the workspace flattened: row r, column c at ``F[r * S + c]``.  Finished chains run
    along unmasked: their joints were copied when they finished (see ``keep_done``), and
    neither swapping them out (one cache line per row per swap) nor masking them (30% slower)
    paid.
    """
    n = len(tok)
    B = 4 * n - 1
    for c in range(cnt):
        F[(n - 1) * S + c] = F[(B + 3) * S + c]
        F[(2 * n - 1) * S + c] = F[(B + 4) * S + c]
        F[(3 * n - 1) * S + c] = F[(B + 5) * S + c]
    for j in range(n - 2, -1, -1):
        for c in range(cnt):
            # all loads first, then the stores
            x, y, z = F[j * S + c], F[(n + j) * S + c], F[(2 * n + j) * S + c]
            xn, yn, zn = F[(j + 1) * S + c], F[(n + j + 1) * S + c], F[(2 * n + j + 1) * S + c]
            l = F[(3 * n + j) * S + c]
            dx = x - xn
            dy = y - yn
            dz = z - zn
            d2 = dx * dx + dy * dy + dz * dz
            ok = d2 > TINY2
            # coincident joints: step from the child back toward the origin, i.e. direction
            # -u and s = l / 1.  Chosen *before* the sqrt and the division, not after: uops
            # waiting on the divider fill the scheduler and stall the loop (18.9 -> 15.5
            # cycles per 8 chains); the bits are those of ``xn - u * l``.
            ex = select(ok, dx, -F[(B + 6) * S + c])
            ey = select(ok, dy, -F[(B + 7) * S + c])
            ez = select(ok, dz, -F[(B + 8) * S + c])
            s = l / np.sqrt(select(ok, d2, F1))
            F[j * S + c] = xn + ex * s
            F[(n + j) * S + c] = yn + ey * s
            F[(2 * n + j) * S + c] = zn + ez * s


@jit
def forward_pass(F, tok, cnt, it, tol32, iters):
    """Root pinned on the origin, each joint toward its old spot at bone length (every column,
    as in ``backward_pass``).  The loop that places the tip also runs the convergence test
    of ``converge`` on it and counts the chains still active and finishing now (the
    caller retires those)."""
    n = len(tok)
    B = 4 * n - 1
    for c in range(cnt):
        F[c] = F[B * S + c]
        F[n * S + c] = F[(B + 1) * S + c]
        F[2 * n * S + c] = F[(B + 2) * S + c]
    nact = np.int32(0)
    fin = np.int32(0)
    for j in range(n - 1):
        last = j == n - 2
        for c in range(cnt):
            x, y, z = F[j * S + c], F[(n + j) * S + c], F[(2 * n + j) * S + c]
            xn, yn, zn = F[(j + 1) * S + c], F[(n + j + 1) * S + c], F[(2 * n + j + 1) * S + c]
            l = F[(3 * n + j) * S + c]
            dx = xn - x
            dy = yn - y
            dz = zn - z
            d2 = dx * dx + dy * dy + dz * dz
            ok = d2 > TINY2
            ex = select(ok, dx, F[(B + 6) * S + c])      # selected before the divider, as above
            ey = select(ok, dy, F[(B + 7) * S + c])
            ez = select(ok, dz, F[(B + 8) * S + c])
            s = l / np.sqrt(select(ok, d2, F1))
            X, Y, Z = x + ex * s, y + ey * s, z + ez * s
            F[(j + 1) * S + c] = X
            F[(n + j + 1) * S + c] = Y
            F[(2 * n + j + 1) * S + c] = Z
            if last:
                tx, ty, tz = X - F[(B + 3) * S + c], Y - F[(B + 4) * S + c], Z - F[(B + 5) * S + c]
                flag = F[(B + 9) * S + c]
                a = flag > F0
                done = tx * tx + ty * ty + tz * tz <= tol32
                iters[c] = select(a, it, iters[c])
                F[(B + 9) * S + c] = select(a & done, -F1, flag)
                # int32 counts (numba widens int arithmetic to int64; the casts keep the
                # vector loop 8 lanes wide)
                nact = np.int32(nact + select(a & (not done), 1, 0))
                fin = np.int32(fin + select(a & done, 1, 0))
    return nact, fin


@jit
def converge(W, F, tok, cnt, it, tol32, iters, done, dcol):
    """The convergence test of a pass for chains of one joint (for longer chains it runs in
    ``forward_pass``): count the pass for active chains, retire those within tolerance;
    returns whether any chain is still active.  The same lines as the test in the forward
    pass's tip loop, on purpose: as an inlined helper there it cost that loop its SIMD form
    (4x slower solve).

    ``tol32`` is the largest float32 <= the float64 tolerance, so ``d2 <= tol32`` decides as
    ``d2 <= tol`` does for every float32 d2, without widening 8 lanes to float64.
    """
    n = len(tok)
    B = 4 * n - 1
    nact = np.int32(0)
    fin = np.int32(0)
    for c in range(cnt):
        dx = F[(n - 1) * S + c] - F[(B + 3) * S + c]
        dy = F[(2 * n - 1) * S + c] - F[(B + 4) * S + c]
        dz = F[(3 * n - 1) * S + c] - F[(B + 5) * S + c]
        flag = F[(B + 9) * S + c]
        a = flag > F0
        hit = dx * dx + dy * dy + dz * dz <= tol32
        iters[c] = select(a, it, iters[c])
        # -1 marks a chain finishing now; ``retire`` takes its copy, outside this SIMD loop
        F[(B + 9) * S + c] = select(a & hit, -F1, flag)
        nact = np.int32(nact + select(a & (not hit), 1, 0))
        fin = np.int32(fin + select(a & hit, 1, 0))
    if fin:
        retire(W, n, cnt, done, dcol)
    return nact > 0


@jit
def retire(W, n, cnt, done, dcol):
    """Chains marked -1 (finishing now) get flag 0 and a copy of their joints (``keep_done``)."""
    B = 4 * n - 1
    for c in range(cnt):
        if W[B + 9, c] < F0:
            W[B + 9, c] = F0
            keep_done(W, n, c, done, dcol)


@jit
def round_down_f32(x):
    """The largest float32 <= the float64 ``x``."""
    y = np.float32(x)
    return select(np.float64(y) > x, np.nextafter(y, np.float32(-np.inf)), y)


@jit
def lockstep(W, tok, cnt, max_iter, tol, iters, done, dcol):
    """Unconstrained FABRIK on the first ``cnt`` columns of ``W`` (rows, S) for chains of
    ``len(tok)`` joints; ``iters`` (cnt,) int32 out."""
    n = len(tok)
    for k in range(cnt):
        iters[k] = 0
    left = prepare(W, n, cnt, tol, True, done, dcol) > 0
    F = W.reshape(W.size)   # a view (a copy would lose the writes: reshape refuses instead)
    tol32 = round_down_f32(tol)
    it = 0
    while it < max_iter and left:
        backward_pass(F, tok, cnt)
        it += 1
        nact, fin = forward_pass(F, tok, cnt, it, tol32, iters)
        if n == 1:
            left = converge(W, F, tok, cnt, it, tol32, iters, done, dcol)
        else:
            if fin:
                retire(W, n, cnt, done, dcol)
            left = nact > 0


# ---------------------------------------------------------------- joint limits (opt-in)

@jit
def constrain_dir(dx, dy, dz, rx, ry, rz, cone, hx, hy, hz):
    """Bend the unit direction d so that it obeys a hinge and a cone relative to reference r.

    Hinge (h non-zero, unit): d is projected into the plane perpendicular to h.  Cone
    (cone < pi): the angle between d and r (r projected into the hinge plane when there is a
    hinge) is clamped to ``cone``, turning d toward r inside the plane they span.  float64.
    h is renormalised here: the wrappers accept axes within 1e-3 of unit length, and an axis
    used at its given length would leave the bone up to that far out of the hinge plane.
    """
    hx, hy, hz = np.float64(hx), np.float64(hy), np.float64(hz)
    if hx * hx + hy * hy + hz * hz > 0.0:
        hx, hy, hz = v_normalize(hx, hy, hz, hx, hy, hz)
        px, py, pz = v_any_perpendicular(hx, hy, hz)
        k = v_dot(rx, ry, rz, hx, hy, hz)
        rx, ry, rz = v_normalize(rx - k * hx, ry - k * hy, rz - k * hz, px, py, pz)
        k = v_dot(dx, dy, dz, hx, hy, hz)
        dx, dy, dz = v_normalize(dx - k * hx, dy - k * hy, dz - k * hz, rx, ry, rz)
    if cone < math.pi:
        hinged = hx * hx + hy * hy + hz * hz > 0.0
        cosang = v_dot(dx, dy, dz, rx, ry, rz)
        cmax = math.cos(cone)
        if cosang < cmax:
            near = False
            if cosang < -0.5:
                # d (nearly) opposite r: d - (d . r) r is then mostly rounding, partly along r
                # (and r, from float32 rows, is unit only to ~1e-7): r renormalised, the part
                # across r projected out once more, and within 1e-6 rad of -r (any side is as
                # good) the fallback f, so that r cos + q sin stays unit (it was not: bones
                # 35-70% long for targets behind the root; found by a review).  Only here, so
                # every other clamped bone keeps its bits.
                if not hinged:
                    rx, ry, rz = v_normalize(rx, ry, rz, rx, ry, rz)
                    cosang = v_dot(dx, dy, dz, rx, ry, rz)
                qx, qy, qz = dx - cosang * rx, dy - cosang * ry, dz - cosang * rz
                k = v_dot(qx, qy, qz, rx, ry, rz)
                qx, qy, qz = qx - k * rx, qy - k * ry, qz - k * rz
                near = qx * qx + qy * qy + qz * qz <= 1e-12
            else:
                qx, qy, qz = dx - cosang * rx, dy - cosang * ry, dz - cosang * rz
            if hinged:
                # in the hinge plane the only way to turn is about h
                fx, fy, fz = hy * rz - hz * ry, hz * rx - hx * rz, hx * ry - hy * rx
            else:
                fx, fy, fz = v_any_perpendicular(rx, ry, rz)
            if near:
                qx, qy, qz = fx, fy, fz
            else:
                qx, qy, qz = v_normalize(qx, qy, qz, fx, fy, fz)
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
def lockstep_limited(W, n, cnt, max_iter, tol, iters, cone, hinge, done, dcol):
    """FABRIK with per-bone cone limits ``cone`` (n-1,) and hinge axes ``hinge`` (n-1, 3).

    Limits are enforced inside both passes at every iteration; the forward pass, which places
    the final positions, enforces them last.  No straight-line shortcut (a straight chain may
    break the limits).  Chains run one after another (the limit logic does not vectorise).
    """
    B = 4 * n - 1
    prepare(W, n, cnt, tol, False, done, dcol)
    for c in range(cnt):
        iters[c] = 0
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


# ---------------------------------------------------------------- rotations + unload

@jit
def rotate_bones(before, after, rot):
    """World rotations follow their bones: rot[i] <- arc(before bone i -> after bone i) * rot[i].

    ``before``/``after`` (n, 3) joint positions, ``rot`` (n, 4).  float64 math.  The tip joint
    has no bone and keeps its rotation; so do a bone of zero length (shorter than 1e-12) before or
    after and one whose vector did not change.  A zero rotation (squared norm <= 1e-30) counts
    as identity.
    """
    for i in range(before.shape[0] - 1):
        bx = np.float64(before[i + 1, 0]) - before[i, 0]
        by = np.float64(before[i + 1, 1]) - before[i, 1]
        bz = np.float64(before[i + 1, 2]) - before[i, 2]
        ax = np.float64(after[i + 1, 0]) - after[i, 0]
        ay = np.float64(after[i + 1, 1]) - after[i, 1]
        az = np.float64(after[i + 1, 2]) - after[i, 2]
        lb = bx * bx + by * by + bz * bz
        la = ax * ax + ay * ay + az * az
        # (a bone that did not turn keeps its rotation bit for bit: a chain solved on entry
        # is left untouched, rotations too, not renormalised)
        if lb <= 1e-24 or la <= 1e-24 or (bx == ax and by == ay and bz == az):
            continue
        ib, ia = 1.0 / math.sqrt(lb), 1.0 / math.sqrt(la)
        qx, qy, qz, qw = q_from_unit_vectors(bx * ib, by * ib, bz * ib, ax * ia, ay * ia, az * ia)
        # a zero rotation counts as identity before the product too (delta * 0 normalised
        # was identity, not delta: the bone's rotation ignored its turn; found by a review)
        px, py, pz, pw = (np.float64(rot[i, 0]), np.float64(rot[i, 1]), np.float64(rot[i, 2]),
                          np.float64(rot[i, 3]))
        if px * px + py * py + pz * pz + pw * pw <= 1e-30:
            px, py, pz, pw = 0.0, 0.0, 0.0, 1.0
        rx, ry, rz, rw = q_normalize(*q_mul(qx, qy, qz, qw, px, py, pz, pw))
        rot[i, 0], rot[i, 1], rot[i, 2], rot[i, 3] = rx, ry, rz, rw


@jit
def unload_block(W, pos, rot, do_rot, c0, cnt, dist2, tmp, done, dcol, row):
    """Write the columns back to chains c0 .. c0+cnt of ``pos`` (done chains from their copies
    in the done store); with ``do_rot`` update ``rot``.

    ``tmp`` (n, 3) float32 holds one chain's solved joints while its rotations are updated;
    ``row`` (>= cnt,) int64 scratch (allocated by the caller before the floating-point mode
    changes, so that nothing here can raise with denormals flushed).
    """
    n = pos.shape[1]
    B = 4 * n - 1
    nd = dcol[0]
    for k in range(cnt):
        dist2[c0 + k] = tip_distance_sq(W, n, k)
    for q in range(nd):
        k = dcol[1 + q]
        dx = done[q, 3 * n - 3] - W[B + 3, k]      # the operations of tip_distance_sq
        dy = done[q, 3 * n - 2] - W[B + 4, k]
        dz = done[q, 3 * n - 1] - W[B + 5, k]
        dist2[c0 + k] = dx * dx + dy * dy + dz * dz
    if do_rot:
        for k in range(cnt):
            row[k] = -1
        for q in range(nd):
            row[dcol[1 + q]] = q
        for k in range(cnt):
            q = row[k]
            if q >= 0:
                after = done[q].reshape((n, 3))
            else:
                for j in range(n):
                    tmp[j, 0], tmp[j, 1], tmp[j, 2] = W[j, k], W[n + j, k], W[2 * n + j, k]
                after = tmp
            rotate_bones(pos[c0 + k], after, rot[c0 + k])
    # eight chains at a time, as in load_block
    P, Wf, ws, V3 = pos.reshape(pos.size), W.reshape(W.size), W.shape[1], 3 * n
    full = V3 // 8 * 8
    k = 0
    while k + 8 <= cnt:
        b = (c0 + k) * V3
        for t in range(0, full, 8):
            transpose8(Wf, value_rows8(t, n, ws, k), P, chain_rows8(b, V3, t))
        for v in range(full, V3):
            r = value_row(v, n)
            for q in range(8):
                P[b + q * V3 + v] = W[r, k + q]
        k += 8
    for q in range(k, cnt):
        c = c0 + q
        for j in range(n):
            pos[c, j, 0], pos[c, j, 1], pos[c, j, 2] = W[j, q], W[n + j, q], W[2 * n + j, q]
    for q in range(nd):      # done chains: their copies over what the passes left
        p = pos[c0 + dcol[1 + q]]
        for j in range(n):
            p[j, 0], p[j, 1], p[j, 2] = done[q, 3 * j], done[q, 3 * j + 1], done[q, 3 * j + 2]


# ---------------------------------------------------------------- one chain, scalar

@jit
def overlaps(a, b):
    """Whether two C-contiguous arrays' byte ranges overlap (then they share memory)."""
    pa, pb = a.ctypes.data, b.ctypes.data
    return a.nbytes > 0 and b.nbytes > 0 and pa < pb + b.nbytes and pb < pa + a.nbytes


@jit
def check_chain(pos, lengths, origin, target):
    """0 if usable, else which input is bad: 1 pos non-finite, 2 lengths non-finite,
    3 lengths negative, 4 origin non-finite, 5 target non-finite, 7/8/9 pos shares memory with
    lengths/origin/target.  Reads only."""
    if overlaps(pos, lengths):
        return 7
    if overlaps(pos, origin):
        return 8
    if overlaps(pos, target):
        return 9
    for j in range(pos.shape[0]):
        for k in range(3):
            if not np.isfinite(pos[j, k]):
                return 1
    for j in range(lengths.shape[0]):
        if not np.isfinite(lengths[j]):
            return 2
        if lengths[j] < 0:
            return 3
    for k in range(3):
        if not np.isfinite(origin[k]):
            return 4
        if not np.isfinite(target[k]):
            return 5
    return 0


@jit
def count_non_finite(a):
    """How many of the values of the 1-D array ``a`` are NaN or inf (x - x is 0 only for
    finite x; an integer count vectorises, an early exit would not)."""
    bad = 0
    for i in range(a.shape[0]):
        bad += select(a[i] - a[i] == 0, 0, 1)
    return bad


@jit
def check_batch(pos, lengths, origins, targets):
    """0 if usable, else which input is bad: 1 positions non-finite, 2 lengths non-finite,
    3 lengths negative, 4 origins non-finite, 5 targets non-finite.  Reads only; every array
    C-contiguous (the wrapper checked)."""
    if count_non_finite(pos.ravel()):
        return 1
    L = lengths.ravel()
    if count_non_finite(L):
        return 2
    neg = 0
    for i in range(L.shape[0]):
        neg += select(L[i] < 0, 1, 0)
    if neg:
        return 3
    if count_non_finite(origins.ravel()):
        return 4
    if count_non_finite(targets.ravel()):
        return 5
    return 0


@jit
def solve_chain(pos, lengths, origin, target, max_iter, tol):
    """Unconstrained FABRIK on one chain ``pos`` (n, 3) in place; returns (passes, tip error^2).

    Inputs are scanned first (``check_chain``); a bad one returns (-code, 0) with nothing written.

    The float32 operations, and their order, are exactly those of the lock-step kernel
    (load_block, prepare, backward_pass, forward_pass, converge), so a chain solved here is
    bit-identical to the same chain solved in a batch; tests check it.  No workspace: a single
    chain is fastest straight on its (n, 3) rows.  Runs with denormals flushed, as every
    FABRIK kernel does (``flush_denormals``).
    """
    mode = flush_denormals()
    res = _solve_chain(pos, lengths, origin, target, max_iter, tol)
    restore_fp_mode(mode)
    return res


@jit
def _solve_chain(pos, lengths, origin, target, max_iter, tol):
    """``solve_chain``'s work, in the floating-point mode its caller set."""
    n = pos.shape[0]
    bad = check_chain(pos, lengths, origin, target)
    if bad:
        return -bad, F0   # nothing written: the wrapper raises
    ox, oy, oz = origin[0], origin[1], origin[2]
    tx, ty, tz = target[0], target[1], target[2]
    dx, dy, dz = tx - ox, ty - oy, tz - oz
    d2 = dx * dx + dy * dy + dz * dz
    ok = d2 > TINY2
    inv = F1 / np.sqrt(select(ok, d2, F1))
    ux = select(ok, dx * inv, F0)
    uy = select(ok, dy * inv, F1)
    uz = select(ok, dz * inv, F0)
    total = F0
    for j in range(n - 1):
        total += lengths[j]
    if np.sqrt(d2) > total:
        px, py, pz = ox, oy, oz
        pos[0, 0], pos[0, 1], pos[0, 2] = px, py, pz
        for j in range(n - 1):
            L = lengths[j]
            px, py, pz = px + ux * L, py + uy * L, pz + uz * L
            pos[j + 1, 0], pos[j + 1, 1], pos[j + 1, 2] = px, py, pz
        return 0, _tip_err(pos, tx, ty, tz)
    if (pos[0, 0] == ox and pos[0, 1] == oy and pos[0, 2] == oz and _tip_err(pos, tx, ty, tz) <= tol
            and _bones_kept(pos, lengths)):
        return 0, _tip_err(pos, tx, ty, tz)
    if n >= 3:
        bow_if_on_line(pos[:, 0], pos[:, 1], pos[:, 2], lengths, ox, oy, oz, ux, uy, uz, tx, ty, tz)
    it = 0
    while it < max_iter:
        # The previous joint stays in registers: each step waits on the last (a latency chain).
        xn, yn, zn = tx, ty, tz
        pos[n - 1, 0], pos[n - 1, 1], pos[n - 1, 2] = xn, yn, zn
        for j in range(n - 2, -1, -1):
            l = lengths[j]
            dx = pos[j, 0] - xn
            dy = pos[j, 1] - yn
            dz = pos[j, 2] - zn
            d2 = dx * dx + dy * dy + dz * dz
            ok = d2 > TINY2
            r = np.sqrt(d2)  # (the test below runs beside the sqrt, off the latency chain)
            s = l / select(ok, r, F1)
            xn = xn + select(ok, dx * s, -ux * l)
            yn = yn + select(ok, dy * s, -uy * l)
            zn = zn + select(ok, dz * s, -uz * l)
            pos[j, 0], pos[j, 1], pos[j, 2] = xn, yn, zn
        x, y, z = ox, oy, oz
        pos[0, 0], pos[0, 1], pos[0, 2] = x, y, z
        for j in range(n - 1):
            l = lengths[j]
            dx = pos[j + 1, 0] - x
            dy = pos[j + 1, 1] - y
            dz = pos[j + 1, 2] - z
            d2 = dx * dx + dy * dy + dz * dz
            ok = d2 > TINY2
            r = np.sqrt(d2)  # (the test below runs beside the sqrt, off the latency chain)
            s = l / select(ok, r, F1)
            x = x + select(ok, dx * s, ux * l)
            y = y + select(ok, dy * s, uy * l)
            z = z + select(ok, dz * s, uz * l)
            pos[j + 1, 0], pos[j + 1, 1], pos[j + 1, 2] = x, y, z
        it += 1
        dx, dy, dz = x - tx, y - ty, z - tz
        if dx * dx + dy * dy + dz * dz <= tol:
            break
    return it, _tip_err(pos, tx, ty, tz)


@jit
def _bones_kept(pos, lengths):
    """``bones_kept`` on an (n, 3) chain: the same float32 operations in the same order."""
    for j in range(pos.shape[0] - 1):
        dx = pos[j + 1, 0] - pos[j, 0]
        dy = pos[j + 1, 1] - pos[j, 1]
        dz = pos[j + 1, 2] - pos[j, 2]
        L = lengths[j]
        if abs(np.sqrt(dx * dx + dy * dy + dz * dz) - L) > LEN_RTOL * L:
            return False
    return True


@jit
def _tip_err(pos, tx, ty, tz):
    n = pos.shape[0]
    dx = pos[n - 1, 0] - tx
    dy = pos[n - 1, 1] - ty
    dz = pos[n - 1, 2] - tz
    return dx * dx + dy * dy + dz * dz


@jit
def solve_chain_rot(pos, rot, lengths, origin, target, max_iter, tol, before):
    """``solve_chain`` plus rotations; ``before`` (>= n, 3) float32 scratch for the old pose."""
    n = pos.shape[0]
    if overlaps(rot, pos) or overlaps(rot, lengths) or overlaps(rot, origin) or overlaps(rot, target):
        return -10, F0
    for j in range(rot.shape[0]):
        for k in range(4):
            if not np.isfinite(rot[j, k]):
                return -6, F0
    b = before[:n]
    for j in range(n):
        b[j, 0], b[j, 1], b[j, 2] = pos[j, 0], pos[j, 1], pos[j, 2]
    mode = flush_denormals()           # the rotations too, as in the batch's unload
    it, e = _solve_chain(pos, lengths, origin, target, max_iter, tol)
    if it >= 0:
        rotate_bones(b, pos, rot)
    restore_fp_mode(mode)
    return it, e


# ---------------------------------------------------------------- entry points

@jit_inline
def block_scratch(n, cnt):
    """Per-block scratch of ``solve_block`` / ``solve_block_limited``: ``tmp`` (n, 3) for one
    chain's joints, the done store ``done`` (cnt, 3n) and ``dcol`` (cnt + 1,) (empty), and
    ``row`` (cnt,) for ``unload_block``."""
    return (np.empty((n, 3), np.float32), np.empty((cnt, 3 * n), np.float32),
            np.zeros(cnt + 1, np.int64), np.empty(cnt, np.int64))


@jit
def solve_block(W, pos, lengths, origins, targets, rot, do_rot, c0, cnt, max_iter, tol, iters, dist2, tok):
    """Solve chains c0 .. c0+cnt of the batch arrays, unconstrained, with workspace ``W``
    (rows, S), for chains of ``len(tok)`` joints.

    ``pos`` (m, n, 3); ``lengths`` (1 or m, n-1); ``origins``/``targets`` (m, 3);
    ``rot`` (m, n, 4) when ``do_rot``; ``iters`` (m,) int32 and ``dist2`` (m,) float32 out.
    """
    tmp, done, dcol, row = block_scratch(pos.shape[1], cnt)
    mode = flush_denormals()           # per block, on whichever thread runs it; no allocation
    # from here to restore_fp_mode, so nothing in between can raise in the flushed mode
    load_block(W, pos, lengths, origins, targets, c0, cnt, False)
    lockstep(W, tok, cnt, max_iter, tol, iters[c0:c0 + cnt], done, dcol)
    unload_block(W, pos, rot, do_rot, c0, cnt, dist2, tmp, done, dcol, row)
    restore_fp_mode(mode)


@jit
def solve_block_limited(W, pos, lengths, origins, targets, rot, do_rot, c0, cnt, max_iter, tol,
                        iters, dist2, cone, hinge):
    """As ``solve_block`` with joint limits (``lockstep_limited``); any workspace width."""
    n = pos.shape[1]
    tmp, done, dcol, row = block_scratch(n, cnt)
    mode = flush_denormals()
    load_block(W, pos, lengths, origins, targets, c0, cnt, True)
    lockstep_limited(W, n, cnt, max_iter, tol, iters[c0:c0 + cnt], cone, hinge, done, dcol)
    unload_block(W, pos, rot, do_rot, c0, cnt, dist2, tmp, done, dcol, row)
    restore_fp_mode(mode)


@jit
def solve_single(pos, lengths, origin, target, rot, do_rot, max_iter, tol, scratch, cone, hinge):
    """One chain with joint limits through the workspace path, ``pos`` (n, 3).

    ``scratch`` (rows(64), 1) float32 is used when n <= 64, longer chains allocate."""
    n = pos.shape[0]
    rows = workspace_rows(n)
    W = scratch[:rows] if rows <= scratch.shape[0] else np.empty((rows, 1), np.float32)
    iters = np.zeros(1, np.int32)
    dist2 = np.zeros(1, np.float32)
    solve_block_limited(W, pos.reshape((1, n, 3)), lengths.reshape((1, n - 1)), origin.reshape((1, 3)),
                        target.reshape((1, 3)), rot.reshape((1, rot.shape[0], 4)), do_rot, 0, 1, max_iter,
                        tol, iters, dist2, cone, hinge)
    return iters[0], dist2[0]


@jit
def solve_batch(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2, tok):
    """Unconstrained chains of ``len(tok)`` joints, serial, in blocks of BLOCK chains."""
    m = pos.shape[0]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((workspace_rows(len(tok)), S), np.float32)
    for b in range(nb):
        c0 = b * BLOCK
        solve_block(W, pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                    max_iter, tol, iters, dist2, tok)


@jit_parallel
def solve_batch_parallel(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2, tok):
    """As ``solve_batch`` with blocks on threads; each block owns its workspace slice."""
    m = pos.shape[0]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((nb, workspace_rows(len(tok)), S), np.float32)
    for b in prange(nb):
        c0 = b * BLOCK
        solve_block(W[b], pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                    max_iter, tol, iters, dist2, tok)


@jit
def solve_batch_limited(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2, cone, hinge):
    """Chains of one length with joint limits, serial, in blocks of BLOCK chains."""
    m, n = pos.shape[0], pos.shape[1]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((workspace_rows(n), min(m, BLOCK)), np.float32)
    for b in range(nb):
        c0 = b * BLOCK
        solve_block_limited(W, pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                            max_iter, tol, iters, dist2, cone, hinge)


@jit_parallel
def solve_batch_limited_parallel(pos, lengths, origins, targets, rot, do_rot, max_iter, tol, iters, dist2,
                                 cone, hinge):
    """As ``solve_batch_limited`` with blocks on threads; each block owns its workspace slice."""
    m, n = pos.shape[0], pos.shape[1]
    nb = (m + BLOCK - 1) // BLOCK
    W = np.empty((nb, workspace_rows(n), BLOCK), np.float32)
    for b in prange(nb):
        c0 = b * BLOCK
        solve_block_limited(W[b], pos, lengths, origins, targets, rot, do_rot, c0, min(BLOCK, m - c0),
                            max_iter, tol, iters, dist2, cone, hinge)


@jit
def _solve_ragged_chain(k, pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol, iters, dist2,
                        before):
    """Chain k of a ragged batch; ``before`` (>= its joints, 3) float32 scratch for rotations."""
    s, e = offsets[k], offsets[k + 1]
    ls = s - k
    n = e - s
    if do_rot:
        it, d2 = solve_chain_rot(pos[s:e], rot[s:e], lengths[ls:ls + n - 1], origins[k], targets[k],
                                 max_iter, tol, before)
    else:
        it, d2 = solve_chain(pos[s:e], lengths[ls:ls + n - 1], origins[k], targets[k], max_iter, tol)
    iters[k] = it
    dist2[k] = d2


@jit
def _ragged_scratch(offsets, ids, g0, g1, do_rot):
    """One rotations scratch for chains ``ids[g0:g1]``: as many rows as the longest (none
    without rotations), so a call allocates once, not once per chain."""
    m = 0
    if do_rot:
        for g in range(g0, g1):
            m = max(m, offsets[ids[g] + 1] - offsets[ids[g]])
    return np.empty((m, 3), np.float32)


RAGGED_CHUNK = 64   # chains per parallel task (one scratch each)


@jit
def solve_ragged(pos, lengths, offsets, ids, origins, targets, rot, do_rot, max_iter, tol, iters, dist2):
    """Chains ``ids`` of mixed lengths packed in ``pos`` (total, 3), one at a time; chain k is
    rows offsets[k]:offsets[k+1]."""
    before = _ragged_scratch(offsets, ids, 0, ids.shape[0], do_rot)
    for g in range(ids.shape[0]):
        _solve_ragged_chain(ids[g], pos, lengths, offsets, origins, targets, rot, do_rot, max_iter, tol,
                            iters, dist2, before)


@jit_parallel
def solve_ragged_parallel(pos, lengths, offsets, ids, origins, targets, rot, do_rot, max_iter, tol, iters,
                          dist2):
    m = ids.shape[0]
    for c in prange((m + RAGGED_CHUNK - 1) // RAGGED_CHUNK):
        g0 = c * RAGGED_CHUNK
        g1 = min(g0 + RAGGED_CHUNK, m)
        before = _ragged_scratch(offsets, ids, g0, g1, do_rot)
        for g in range(g0, g1):
            _solve_ragged_chain(ids[g], pos, lengths, offsets, origins, targets, rot, do_rot, max_iter,
                                tol, iters, dist2, before)


@jit
def gather_chains(pos, lengths, offsets, origins, targets, rot, do_rot, ids, P, L, O, T, Rg):
    """Chains ``ids`` of a ragged batch, all of n = P.shape[1] joints, into batch arrays:
    ``P`` (k, n, 3), ``L`` (k, n-1), ``O``/``T`` (k, 3), and with ``do_rot`` ``Rg`` (k, n, 4)."""
    n = P.shape[1]
    for g in range(ids.shape[0]):
        k = ids[g]
        s = offsets[k]
        for j in range(n):
            for d in range(3):
                P[g, j, d] = pos[s + j, d]
            if do_rot:
                for d in range(4):
                    Rg[g, j, d] = rot[s + j, d]
        for j in range(n - 1):
            L[g, j] = lengths[s - k + j]
        for d in range(3):
            O[g, d] = origins[k, d]
            T[g, d] = targets[k, d]


@jit
def scatter_chains(pos, offsets, rot, do_rot, ids, P, Rg, it_g, d2_g, iters, dist2):
    """The inverse of ``gather_chains`` for the results: joints (and rotations), passes and
    squared tip errors back to the ragged batch's rows."""
    n = P.shape[1]
    for g in range(ids.shape[0]):
        k = ids[g]
        s = offsets[k]
        for j in range(n):
            for d in range(3):
                pos[s + j, d] = P[g, j, d]
            if do_rot:
                for d in range(4):
                    rot[s + j, d] = Rg[g, j, d]
        iters[k] = it_g[g]
        dist2[k] = d2_g[g]
