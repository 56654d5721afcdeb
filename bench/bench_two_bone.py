"""Two-bone IK speed: one batched njit call over 100,000 limbs vs the pure-Python reference
(on a 2,000-limb subset, compared per limb) vs a numpy-vectorised implementation, plus the
overhead of a single ``two_joint_ik`` call.

    pytest bench/bench_two_bone.py --benchmark-only -s

records ns per limb in the shared summary (bench/conftest.py) with the issue's targets as
ratio / limit lines: >= 300x the reference, >= 10x numpy, <= 2.5 ns/limb on one core.  Every
benchmark makes a warm-up call first, so compilation / cache loading is never timed.
"""
import os
import sys

import numpy as np
import pytest
from numba import njit
from scipy.spatial.transform import Rotation as R

sys.path.insert(0, os.path.dirname(__file__))
from _numpy_two_bone import two_bone_ik_numpy  # noqa: E402
from conftest import limit, ratio  # noqa: E402

from meep_ik.reference import two_bone as ref  # noqa: E402
from meep_ik.two_bone import MISSED, two_bone_ik_batch, two_joint_ik, warmup  # noqa: E402

N = 100_000
N_REF = 2_000
F32 = np.float32


@pytest.fixture(scope="module")
def limbs():
    """N random limbs under random parents, each with a reachable 3-D target."""
    rng = np.random.default_rng(0)
    parent, a_lr, b_lr = (R.random(N, random_state=s) for s in (1, 2, 3))
    a = rng.normal(size=(N, 3))
    ob, oc = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    a_gr = parent * a_lr
    b = a + a_gr.apply(ob)
    b_gr = a_gr * b_lr
    c = b + b_gr.apply(oc)
    lab, lbc = np.linalg.norm(ob, axis=1), np.linalg.norm(oc, axis=1)
    lo, hi = np.abs(lab - lbc) + 0.01, lab + lbc - 0.01
    u = rng.normal(size=(N, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    t = a + u * (lo + rng.uniform(0.02, 0.98, N) * (hi - lo))[:, None]
    f = lambda x: np.ascontiguousarray(x, F32)  # noqa: E731
    warmup()
    return dict(a=f(a), b=f(b), c=f(c), t=f(t), a_gr=f(a_gr.as_quat()), b_gr=f(b_gr.as_quat()),
                a_lr=f(a_lr.as_quat()), b_lr=f(b_lr.as_quat()))


def _batch(benchmark, record, limbs, name, **kw):
    d = limbs
    a_lr, b_lr, status = d["a_lr"].copy(), d["b_lr"].copy(), np.empty(N, np.uint8)

    def reset():
        a_lr[:] = d["a_lr"]
        b_lr[:] = d["b_lr"]

    def run():
        two_bone_ik_batch(d["a"], d["b"], d["c"], d["t"], 0.01, d["a_gr"], d["b_gr"], a_lr, b_lr,
                          status=status, **kw)

    run()                                                   # warm-up
    reset()
    benchmark.pedantic(run, setup=reset, rounds=40, warmup_rounds=2)
    assert (status & MISSED == 0).mean() > 0.999
    record(f"two-bone 100k, {name}", benchmark, N)


def test_batch_serial(benchmark, record, limbs):
    _batch(benchmark, record, limbs, "njit batch, serial")


def test_batch_parallel(benchmark, record, limbs):
    _batch(benchmark, record, limbs, "njit batch, parallel", parallel=True)


def test_batch_per_limb_weights_and_reached(benchmark, record, limbs):
    """The other compiled variant: (N,) weights in, a reached mask out."""
    _batch(benchmark, record, limbs, "njit batch, per-limb weight + reached",
           weight=np.ones(N, F32), reached=np.empty(N, np.bool_))


@njit(cache=True, error_model="numpy")
def _touch_only(a, b, c, t, a_gr, b_gr, a_lr, b_lr, status):
    """Reads and writes exactly the buffers the solver does, with almost no arithmetic: the
    data-movement floor of the (N, 3) / (N, 4) layout on this machine."""
    n = status.shape[0]
    a, b, c, t = a.reshape(-1), b.reshape(-1), c.reshape(-1), t.reshape(-1)
    a_gr, b_gr, a_lr, b_lr = a_gr.reshape(-1), b_gr.reshape(-1), a_lr.reshape(-1), b_lr.reshape(-1)
    u1, u2, u3, u4 = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)
    for i in range(n):
        u = np.uint64(i)
        j, k = u3 * u, u4 * u
        s = (a[j] + a[j + u1] + a[j + u2] + b[j] + b[j + u1] + b[j + u2]
             + c[j] + c[j + u1] + c[j + u2] + t[j] + t[j + u1] + t[j + u2])
        g = (a_gr[k] + a_gr[k + u1] + a_gr[k + u2] + a_gr[k + u3]
             + b_gr[k] + b_gr[k + u1] + b_gr[k + u2] + b_gr[k + u3])
        for q in (a_lr, b_lr):
            x0, x1, x2, x3 = q[k] + s, q[k + u1] + g, q[k + u2] - s, q[k + u3] - g
            q[k], q[k + u1], q[k + u2], q[k + u3] = x3, x2, x1, x0
        status[u] = 1 if s > g else 0


def test_memory_floor(benchmark, record, limbs):
    d = limbs
    a_lr, b_lr, status = d["a_lr"].copy(), d["b_lr"].copy(), np.empty(N, np.uint8)

    def run():
        _touch_only(d["a"], d["b"], d["c"], d["t"], d["a_gr"], d["b_gr"], a_lr, b_lr, status)

    run()
    benchmark.pedantic(run, rounds=40, warmup_rounds=2)
    record("two-bone 100k, data movement only (floor)", benchmark, N)


def test_numpy_vectorised(benchmark, record, limbs):
    d = limbs
    a_lr, b_lr = d["a_lr"].copy(), d["b_lr"].copy()

    def run():
        return two_bone_ik_numpy(d["a"], d["b"], d["c"], d["t"], 0.01, d["a_gr"], d["b_gr"], a_lr, b_lr)

    run()
    status = benchmark.pedantic(run, rounds=5, warmup_rounds=0)
    assert (status & MISSED == 0).mean() > 0.999
    record("two-bone 100k, numpy vectorised", benchmark, N)


def test_reference_subset(benchmark, record, limbs):
    rows = {k: v[:N_REF].astype(float).tolist() for k, v in limbs.items()}

    def run():
        return ref.two_bone_ik_batch(rows["a"], rows["b"], rows["c"], rows["t"], 0.01, rows["a_gr"],
                                     rows["b_gr"], [list(x) for x in rows["a_lr"]],
                                     [list(x) for x in rows["b_lr"]])

    run()
    status = benchmark.pedantic(run, rounds=3, warmup_rounds=0)
    assert sum(s & MISSED == 0 for s in status) > 0.99 * N_REF
    record("two-bone, pure-Python reference (2k subset)", benchmark, N_REF)


def test_single_call_overhead(benchmark, record, limbs):
    """One ``two_joint_ik`` call (wrapper checks + kernel); the local rotations are reset in
    ``setup``, outside the timed call (the copies were ~0.3 us of the figure; review)."""
    d = {k: v[0].copy() for k, v in limbs.items()}
    a_lr, b_lr = d["a_lr"].copy(), d["b_lr"].copy()

    def reset():
        a_lr[:] = d["a_lr"]
        b_lr[:] = d["b_lr"]

    def run():
        return two_joint_ik(d["a"], d["b"], d["c"], d["t"], 0.01, d["a_gr"], d["b_gr"], a_lr, b_lr)

    reset()
    assert run()
    benchmark.pedantic(run, setup=reset, rounds=3000, warmup_rounds=10)
    record("two-bone, single two_joint_ik call, per call", benchmark, 1)


ratio("two-bone 100k: reference / njit (per limb)", "two-bone, pure-Python reference (2k subset)",
      "two-bone 100k, njit batch, serial", 300)
ratio("two-bone 100k: numpy vectorised / njit", "two-bone 100k, numpy vectorised",
      "two-bone 100k, njit batch, serial", 10)
ratio("two-bone 100k: njit / data-movement floor (report only)", "two-bone 100k, njit batch, serial",
      "two-bone 100k, data movement only (floor)")
limit("two-bone 100k njit, one core, ns per limb", "two-bone 100k, njit batch, serial", 2.5)
