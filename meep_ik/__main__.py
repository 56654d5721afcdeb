"""``python -m meep_ik``: the main job on an embedded default scene.

Solves a 6-joint arm reaching a target with FABRIK (positions and rotations), then a crowd of
10,000 identical 8-joint chains in one batched call, and prints what it did.
"""
import sys
import time

import numpy as np


def _r(a, nd=3):
    return [round(float(v), nd) for v in np.ravel(a)]


def _arm_demo(out):
    from meep_ik import fabrik_solve

    f = np.float32
    lengths = np.array([0.30, 0.28, 0.25, 0.20, 0.12], f)           # metres, root first
    positions = np.zeros((6, 3), f)
    positions[1:, 1] = np.cumsum(lengths)                          # straight up along +Y
    rotations = np.tile(np.array([0, 0, 0, 1], f), (6, 1))         # identity, x y z w
    origin = positions[0].copy()
    target = np.array([0.55, 0.60, 0.35], f)
    before = positions.copy()
    res = fabrik_solve(positions, rotations, lengths, origin, target, max_iterations=20)
    out(f"FABRIK arm: {len(positions)} joints, bone lengths {_r(lengths)} m")
    out(f"  target {_r(target)}  reached in {res.iterations} passes, "
        f"tip error {np.sqrt(res.distance_sq) * 1000:.3f} mm")
    for j, (p0, p1, q) in enumerate(zip(before, positions, rotations)):
        out(f"  joint {j}: {_r(p0)} -> {_r(p1)}  rotation {_r(q)}")
    kept = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    out(f"  bone lengths after: {_r(kept, 5)} (kept: {bool(np.allclose(kept, lengths, rtol=1e-5))})")


def _crowd_demo(out):
    from meep_ik import fabrik_solve_batch

    f = np.float32
    rng = np.random.default_rng(7)
    m, n = 10_000, 8
    lengths = np.full(n - 1, 0.25, f)
    positions = np.zeros((m, n, 3), f)
    positions[:, :, 1] = np.arange(n) * 0.25
    origins = np.zeros((m, 3), f)
    d = rng.normal(size=(m, 3))
    targets = (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.3, 2.0, (m, 1))).astype(f)
    start = positions.copy()
    fabrik_solve_batch(positions, lengths, origins, targets, 10)   # first call loads the kernel
    positions[:] = start
    t0 = time.perf_counter()
    res = fabrik_solve_batch(positions, lengths, origins, targets, 10)
    dt = time.perf_counter() - t0
    reach = lengths.sum()
    reachable = np.linalg.norm(targets, axis=1) <= reach
    err = np.sqrt(res.distance_sq)
    out(f"FABRIK crowd: {m} chains x {n} joints, one batched call, {dt * 1e3:.2f} ms "
        f"({dt / m * 1e9:.0f} ns per chain)")
    out(f"  reachable targets: {int(reachable.sum())}, median tip error {np.median(err[reachable]) * 1000:.4f} mm, "
        f"mean passes {res.iterations[reachable].mean():.2f}")
    out(f"  unreachable targets: {int((~reachable).sum())}, chains laid straight toward them "
        f"(0 passes: {bool((res.iterations[~reachable] == 0).all())})")


def main(argv=None, out=print):
    _arm_demo(out)
    _crowd_demo(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
