"""One-bone surface alignment (1BSA) speed: one batched njit call over 100,000 bones vs the
pure-Python reference (on a 2,000-bone subset, compared per bone), in one run.

    pytest bench/bench_one_bone.py --benchmark-only -s

Issue targets: <= 2 ns per bone on one core, >= 300x the reference.  The headline line is a
shared axis at full weight (every bone within its limit takes the exact-arc path); also: the
same at weight 0.5 (the angle path), per-bone axes and weights (also at full weight, as the
ECS passes them), parent rotations, in place, parallel, per-call overhead, and the whole
terrain flow (two raycast passes + alignment) per bone.  Warm-up calls first: compilation /
cache loading is never timed.

Also data-movement floors, to read the limits against on a shared machine: kernels that only
read a 100k batch's inputs (rotations and normals; with per-bone axes, weights and limits
too) and write the output rotations, one multiply per value, printed as "solve / floor".  A
floor is the part of a line that no change to the arithmetic can remove: the batch (4.4 MB,
6.4 MB per-bone) lives in L3 here, not in a core's 2 MB L2, and another tenant's memory
traffic slows it.
"""
import math
import os
import sys

import numpy as np
import pytest
from numba import njit

sys.path.insert(0, os.path.dirname(__file__))
from conftest import limit, ratio  # noqa: E402

from meep_ik.one_bone import align_bones, align_bones_to_terrain, warmup  # noqa: E402
from meep_ik.reference import one_bone as ref  # noqa: E402
from meep_ik._kernels._llvm import prefer_512_bit_vectors  # noqa: E402
from meep_ik.terrain import Terrain  # noqa: E402

F = np.float32
N = 100_000
N_REF = 2_000
UP = np.array([0.0, 1.0, 0.0], F)


@pytest.fixture(scope="module")
def bones():
    warmup()
    rng = np.random.default_rng(0)
    unit = lambda v: (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(F)  # noqa: E731
    d = dict(q=unit(rng.normal(size=(N, 4))), par=unit(rng.normal(size=(N, 4))),
             axes=unit(rng.normal(size=(N, 3))), normals=unit(rng.normal(size=(N, 3))),
             w=rng.uniform(0.2, 1.0, N).astype(F), lim=rng.uniform(0.5, 3.0, N).astype(F))
    return d


def _solve(benchmark, record, name, args, kwargs, n=N, rounds=40):
    align_bones(*args, **kwargs)                                  # warm-up
    benchmark.pedantic(align_bones, args=args, kwargs=kwargs, rounds=rounds, warmup_rounds=2)
    return record(name, benchmark, n)


def test_njit_shared_axis(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    _solve(benchmark, record, "1BSA 100k, shared axis, scalar weight [njit]",
           (b["q"], UP, b["normals"]), dict(strength=1.0, limit=math.pi, out=out))


@njit(cache=True)
def _data_movement_floor(rot, normals, out):
    """out = rot * (sum of the normal): the headline's reads and writes, one op per value,
    written like the kernel's loops (flat views, unsigned indices, 512-bit vectors)."""
    prefer_512_bit_vectors()
    rf = rot.reshape(rot.size)
    nf = normals.reshape(normals.size)
    of = out.reshape(out.size)
    for i in range(np.uint64(rot.shape[0])):
        j = np.uint64(4) * i
        j3 = np.uint64(3) * i
        s = nf[j3] + nf[j3 + np.uint64(1)] + nf[j3 + np.uint64(2)]
        of[j] = rf[j] * s
        of[j + np.uint64(1)] = rf[j + np.uint64(1)] * s
        of[j + np.uint64(2)] = rf[j + np.uint64(2)] * s
        of[j + np.uint64(3)] = rf[j + np.uint64(3)] * s


@njit(cache=True)
def _data_movement_floor_per_bone(rot, normals, axes, weight, limit, out):
    """The same with the per-bone line's inputs: axes (n, 3), weights and limits (n,)."""
    prefer_512_bit_vectors()
    rf = rot.reshape(rot.size)
    nf = normals.reshape(normals.size)
    af = axes.reshape(axes.size)
    of = out.reshape(out.size)
    for i in range(np.uint64(rot.shape[0])):
        j = np.uint64(4) * i
        j3 = np.uint64(3) * i
        s = (nf[j3] + nf[j3 + np.uint64(1)] + nf[j3 + np.uint64(2)] + af[j3]
             + af[j3 + np.uint64(1)] + af[j3 + np.uint64(2)] + weight[i] + limit[i])
        of[j] = rf[j] * s
        of[j + np.uint64(1)] = rf[j + np.uint64(1)] * s
        of[j + np.uint64(2)] = rf[j + np.uint64(2)] * s
        of[j + np.uint64(3)] = rf[j + np.uint64(3)] * s


def test_data_movement_floor_per_bone(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    args = (b["q"], b["normals"], b["axes"], b["w"], b["lim"], out)
    _data_movement_floor_per_bone(*args)                          # compile / load: not timed
    benchmark.pedantic(_data_movement_floor_per_bone, args=args, rounds=40, warmup_rounds=2)
    record("1BSA 100k data-movement floor, per-bone inputs [njit]", benchmark, N)


def test_data_movement_floor(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    _data_movement_floor(b["q"], b["normals"], out)                # compile / load: not timed
    benchmark.pedantic(_data_movement_floor, args=(b["q"], b["normals"], out), rounds=40,
                       warmup_rounds=2)
    record("1BSA 100k data-movement floor (reads + writes only) [njit]", benchmark, N)


def test_njit_shared_axis_partial_weight(benchmark, record, bones):
    """The same batch at weight 0.5: every bone takes the angle path (atan / sin / cos
    polynomials) instead of the exact arc, for the cost of each path side by side."""
    b = bones
    out = np.empty_like(b["q"])
    _solve(benchmark, record, "1BSA 100k, shared axis, weight 0.5 (angle path) [njit]",
           (b["q"], UP, b["normals"]), dict(strength=0.5, limit=math.pi, out=out))


def test_njit_per_bone(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    _solve(benchmark, record, "1BSA 100k, per-bone axes/weights/limits [njit]",
           (b["q"], b["axes"], b["normals"], b["w"], None, b["lim"]), dict(out=out))


@pytest.mark.parametrize("lim_value, label", [
    (math.pi, "1BSA 100k, per-bone axes, weight 1, limit pi (all exact arcs) [njit]"),
    (0.9 * math.pi, "1BSA 100k, per-bone axes, weight 1, limit 0.9 pi (mixed blocks) [njit]")])
def test_njit_per_bone_full_weight(benchmark, record, bones, lim_value, label):
    """Per-bone axes, weights and limits as the ECS passes them, at full weight (feet in
    contact).  With limit pi every bone takes the exact arc; with Meep's default 0.9 pi the
    ~2% of these random bones that start more than 0.9 pi away are clamped, so nearly every
    block of 256 mixes both paths and runs both (the worst case for a full-weight batch)."""
    b = bones
    out = np.empty_like(b["q"])
    w = np.ones(N, np.float32)
    lim = np.full(N, lim_value, np.float32)
    _solve(benchmark, record, label, (b["q"], b["axes"], b["normals"], w, None, lim),
           dict(out=out))


def test_njit_parents(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    _solve(benchmark, record, "1BSA 100k, per-bone + parent rotations [njit]",
           (b["q"], b["axes"], b["normals"], b["w"], None, b["lim"]),
           dict(parent_rotations=b["par"], out=out))


def test_njit_inplace(benchmark, record, bones):
    b = bones
    q = b["q"].copy()
    _solve(benchmark, record, "1BSA 100k, per-bone, in place [njit]",
           (q, b["axes"], b["normals"], b["w"], None, b["lim"]), {})


def test_njit_parallel(benchmark, record, bones):
    b = bones
    out = np.empty_like(b["q"])
    _solve(benchmark, record, "1BSA 100k, per-bone, parallel=True [njit]",
           (b["q"], b["axes"], b["normals"], b["w"], None, b["lim"]), dict(out=out, parallel=True))


def test_single_bone_call(benchmark, record, bones):
    b = bones
    q = b["q"][:1].copy()
    _solve(benchmark, record, "1BSA batch of 1, per call [njit]",
           (q, UP, b["normals"][:1]), dict(out=np.empty_like(q)), n=1, rounds=3000)


def test_reference(benchmark, record, bones):
    b = bones
    args = (b["q"][:N_REF].tolist(), b["axes"][:N_REF].tolist(), b["normals"][:N_REF].tolist(),
            b["w"][:N_REF].tolist(), b["lim"][:N_REF].tolist())
    got = benchmark.pedantic(ref.align_bones, args=args, rounds=5, warmup_rounds=1)
    record("1BSA per-bone [pure-Python reference, 2k subset]", benchmark, N_REF)
    fast = align_bones(b["q"][:N_REF], b["axes"][:N_REF], b["normals"][:N_REF], b["w"][:N_REF],
                       None, b["lim"][:N_REF], out=np.empty((N_REF, 4), F))
    got = np.array(got)
    err = np.minimum(np.abs(got - fast).max(1), np.abs(got + fast).max(1))
    assert err.max() < 1e-5                                       # same answer, bone by bone


def test_terrain_flow(benchmark, record, bones):
    """Contact step (two heightfield raycast passes) + alignment, 100k feet on the real DEM."""
    cbook = pytest.importorskip("matplotlib.cbook")
    e = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float64)
    t = Terrain.from_heightfield(((e - e.min()) * (0.5 / 74.5)).astype(F), 0.5)
    rng = np.random.default_rng(1)
    lo, hi = t.bounds
    xz = rng.uniform(lo[[0, 2]] + 1, hi[[0, 2]] - 1, (N, 2))
    g = t.raycast(np.stack([xz[:, 0], np.full(N, hi[1] + 1), xz[:, 1]], 1).astype(F),
                  np.tile(np.array([0, -1, 0], F), (N, 1))).point
    bone = (g + np.array([0, 0.02, 0], F)).astype(F)
    parent = (g + np.array([0.05, 0.45, 0.0], F)).astype(F)
    q = bones["q"].copy()
    kw = dict(distance=(0.0, 0.2))
    align_bones_to_terrain(t, q, UP, parent, bone, 0.45, **kw)
    benchmark.pedantic(align_bones_to_terrain, args=(t, q, UP, parent, bone, 0.45), kwargs=kw,
                       rounds=10, warmup_rounds=1)
    record("1BSA 100k on the DEM, contact step + alignment, per bone", benchmark, N)


limit("1BSA 100k njit, one core, shared axis", "1BSA 100k, shared axis, scalar weight [njit]", 2.0)
limit("1BSA 100k njit, one core, per-bone", "1BSA 100k, per-bone axes/weights/limits [njit]", 2.0)
ratio("1BSA 100k shared axis / data-movement floor (report only)",
      "1BSA 100k, shared axis, scalar weight [njit]",
      "1BSA 100k data-movement floor (reads + writes only) [njit]")
ratio("1BSA 100k per-bone / data-movement floor (report only)",
      "1BSA 100k, per-bone axes/weights/limits [njit]",
      "1BSA 100k data-movement floor, per-bone inputs [njit]")
ratio("1BSA reference / njit (per bone)", "1BSA per-bone [pure-Python reference, 2k subset]",
      "1BSA 100k, per-bone axes/weights/limits [njit]", 300)
