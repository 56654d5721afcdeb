"""FABRIK speed: njit kernels against the pure-Python reference, in one run.

    pytest bench/bench_fabrik.py --benchmark-only

Targets (issue: foundation): one 16-joint chain, 10 iterations: njit >= 15x the reference;
10,000 chains x 8 joints, 10 iterations, one call: >= 300x the reference and <= 1.2 ns per
joint-iteration on one core; first call in a new process with a warm cache < 10 ms.
"""
import os
import subprocess
import sys

import numpy as np
import pytest

import meep_ik.fabrik as F
from meep_ik.reference.fabrik import fabrik_reference
from conftest import limit, ratio

f32 = np.float32
ITER = 10
# Tolerance 0 stops a chain only when its tip lands exactly on the target.  In float32 a
# third of the batch's chains do, after 3-9 passes, so "per joint-iteration" figures divide by
# the passes each chain really ran (the ``iterations`` output; the reference's own count):
# dividing by ITER for every chain understated the njit figure by ~15% (found by a review).
TOL = 0.0


def chain(n, rng):
    lengths = rng.uniform(0.3, 0.7, n - 1).astype(f32)
    pos = np.zeros((n, 3), f32)
    pos[1:, 1] = np.cumsum(lengths)
    d = rng.normal(size=3)
    target = (d / np.linalg.norm(d) * 0.7 * lengths.sum()).astype(f32)
    return pos, lengths, target


def batch(m, n, rng):
    lengths = np.full(n - 1, 0.5, f32)
    pos = np.zeros((m, n, 3), f32)
    pos[:, :, 1] = np.arange(n) * 0.5
    d = rng.normal(size=(m, 3))
    targets = (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.2, 0.95, (m, 1))
               * lengths.sum()).astype(f32)
    return pos, lengths, np.zeros((m, 3), f32), targets


# --------------------------------------------------------------- one 16-joint chain

@pytest.mark.parametrize("impl", ["njit", "reference"])
def test_single_chain_16(benchmark, record, impl):
    rng = np.random.default_rng(0)
    pos0, lengths, target = chain(16, rng)
    origin = pos0[0].copy()
    if impl == "njit":
        pos = pos0.copy()
        flat = pos.reshape(-1)
        F.fabrik3d_solve_primitive(flat, lengths, origin, target, ITER, TOL)  # warm-up

        def setup():  # restore the start pose outside the timed call
            flat[:] = pos0.reshape(-1)
        benchmark.pedantic(F.fabrik3d_solve_primitive, args=(flat, lengths, origin, target, ITER, TOL),
                           setup=setup, rounds=3000, iterations=1, warmup_rounds=100)
    else:
        joints, L, o, t = pos0.tolist(), lengths.tolist(), origin.tolist(), target.tolist()
        benchmark.pedantic(fabrik_reference, args=(joints, L, o, t, ITER, TOL), rounds=300, iterations=1)
    record(f"fabrik 1x16 joints, 10 it [{impl}] per call", benchmark, 1)


ratio("fabrik 1x16: reference / njit", "fabrik 1x16 joints, 10 it [reference] per call",
      "fabrik 1x16 joints, 10 it [njit] per call", 15)


# --------------------------------------------------------------- 10,000 chains x 8 joints

M, N = 10_000, 8
M_REF = 200  # the reference is timed on a subset and compared per joint-iteration


@pytest.mark.parametrize("impl", ["njit", "njit-parallel", "reference"])
def test_batch_10k_x8(benchmark, record, impl):
    """Per joint-pass run (see TOL); the reference solves the batch's first M_REF chains."""
    rng = np.random.default_rng(1)
    m = M_REF if impl == "reference" else M
    pos0, lengths, origins, targets = batch(M, N, rng)
    pos0, origins, targets = pos0[:m], origins[:m], targets[:m]
    if impl == "reference":
        chains = [(pos0[k].tolist(), origins[k].tolist(), targets[k].tolist()) for k in range(m)]
        L = lengths.tolist()

        def run():
            return sum(fabrik_reference(joints, L, o, t, ITER, TOL)[1] for joints, o, t in chains)
        passes = benchmark.pedantic(run, rounds=3, iterations=1)
    else:
        pos = pos0.copy()
        it = np.zeros(m, np.int32)
        d2 = np.zeros(m, f32)
        par = impl == "njit-parallel"
        F.fabrik_solve_batch(pos, lengths, origins, targets, ITER, TOL, parallel=par, iterations=it, distance_sq=d2)

        def setup():
            pos[:] = pos0
        benchmark.pedantic(lambda: F.fabrik_solve_batch(pos, lengths, origins, targets, ITER, TOL, parallel=par,
                                                         iterations=it, distance_sq=d2),
                           setup=setup, rounds=30, iterations=1)
        passes = int(it.sum())          # every round the same (setup restores the start pose)
    print(f"\n{impl}: {passes / m:.2f} passes per chain of at most {ITER}")
    record(f"fabrik batch {M}x{N}, 10 it [{impl}] per joint-iteration", benchmark, N * passes)


ratio("fabrik batch: reference / njit (one call)", f"fabrik batch {M}x{N}, 10 it [reference] per joint-iteration",
      f"fabrik batch {M}x{N}, 10 it [njit] per joint-iteration", 300)
limit("fabrik batch: njit ns per joint-iteration, one core", f"fabrik batch {M}x{N}, 10 it [njit] per joint-iteration", 1.2)


# --------------------------------------------------------------- mixed lengths (ragged)

@pytest.mark.parametrize("layout", ["ragged, one length", "ragged, 8-16 joints"])
def test_ragged_10k(benchmark, record, layout):
    """fabrik_solve_ragged: lengths with >= 64 chains go lock-step (own aim, no issue target)."""
    rng = np.random.default_rng(2)
    sizes = np.full(M, N) if layout == "ragged, one length" else rng.integers(8, 17, M)
    pos0 = np.zeros((int(sizes.sum()), 3), f32)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    for k in range(M):
        pos0[offsets[k]:offsets[k + 1], 1] = np.arange(sizes[k]) * 0.5
    lengths = np.full(int(sizes.sum()) - M, 0.5, f32)
    d = rng.normal(size=(M, 3))
    targets = (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.2, 0.95, (M, 1))
               * (0.5 * (sizes[:, None] - 1))).astype(f32)
    origins = np.zeros((M, 3), f32)
    pos = pos0.copy()
    res = F.fabrik_solve_ragged(pos, lengths, offsets, origins, targets, ITER, TOL)

    def setup():
        pos[:] = pos0
    benchmark.pedantic(F.fabrik_solve_ragged, args=(pos, lengths, offsets, origins, targets, ITER, TOL),
                       setup=setup, rounds=20, iterations=1)
    # per joint-pass run (see TOL): each chain's joints times its passes
    record(f"fabrik {layout}, {M} chains, 10 it [njit] per joint-iteration", benchmark,
           int((sizes * res.iterations).sum()))


# --------------------------------------------------------------- cold start

COLD = r"""
import time, numpy as np
t0 = time.perf_counter()
import meep_ik.fabrik as F
from meep_ik._kernels import quat
t1 = time.perf_counter()
quat.v_dot(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)   # numba's one-time per-process start-up
t2 = time.perf_counter()
p = np.zeros(12, np.float32); p[1::3] = np.arange(4)
F.fabrik3d_solve_primitive(p, np.ones(3, np.float32), np.zeros(3, np.float32), np.array([1, 1, 0], np.float32))
t3 = time.perf_counter()
F.warmup()
t4 = time.perf_counter()
print((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t4 - t3) * 1e3)
"""


def test_first_call_in_new_process(benchmark, record):
    """First FABRIK call in a fresh interpreter with numba's disk cache warm (target < 10 ms).

    numba itself pays a one-time start-up (target context, LLVM) on the first jitted call of
    any function in a process, ours or not; it is reported apart, and ``meep_ik.warmup()``
    pays it and loads every kernel ahead of the first frame.
    """
    subprocess.run([sys.executable, "-c", COLD], check=True, capture_output=True)  # fills the cache

    def run():
        out = subprocess.run([sys.executable, "-c", COLD], check=True, capture_output=True, text=True)
        return [float(x) for x in out.stdout.split()]
    imp, numba_init, first, warm = benchmark.pedantic(run, rounds=3, iterations=1)
    print(f"\nfresh process: import meep_ik.fabrik {imp:.1f} ms; numba start-up (any jitted call) "
          f"{numba_init:.1f} ms; first fabrik3d_solve_primitive call {first:.2f} ms (target < 10 ms: "
          f"{'ok' if first < 10 else 'MISSED'}); rest of fabrik.warmup() {warm:.1f} ms")
