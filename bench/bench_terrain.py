"""Terrain raycast speed: the Embree path and the heightfield fast path, in one run.

    pytest bench/bench_terrain.py --benchmark-only -s

* 1,000,000 downward rays on a 256 x 256-cell heightfield, through Embree (its mesh, 131,072
  triangles) including the whole Python call (checks, recentring, Embree, normals); rays in
  grid order (a crowd scan; coherent) and in random order (incoherent).  Target >= 5 M rays/s
  on one core, i.e. <= 200 ns per ray.
* Per-call overhead of the Embree path for batches of 1, 100, 10,000 rays.
* The same rays through the njit heightfield kernel (no Embree): target <= 25 ns per ray, and
  its ratio to the Embree path.
Every benchmark makes a warm-up call first (compilation / cache loading / scene build).
"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from conftest import limit, ratio  # noqa: E402

from meep_ik.terrain import Terrain, warmup  # noqa: E402

F = np.float32
CELLS = 256
M = 1_000_000


@pytest.fixture(scope="module")
def scene():
    warmup()
    x = np.arange(CELLS + 1) * 0.5
    rng = np.random.default_rng(0)
    h = (np.sin(0.21 * x)[:, None] * np.cos(0.17 * x)[None, :] * 2.0
         + rng.normal(0, 0.03, (CELLS + 1, CELLS + 1))).astype(F)
    t = Terrain.from_heightfield(h, 0.5, (-64.0, 0.0, -64.0))
    side = 1000
    g = (np.arange(side) + 0.5) * (CELLS * 0.5 / side) - 64.0
    X, Z = np.meshgrid(g, g, indexing="ij")
    o = np.stack([X.ravel(), np.full(M, 5.0), Z.ravel()], 1).astype(F)
    d = np.zeros_like(o)
    d[:, 1] = -1.0
    shuffled = np.ascontiguousarray(o[rng.permutation(M)])
    out = t.raycast(o[:10], d[:10], backend="embree")          # builds the scene
    return dict(t=t, o=o, o_rand=shuffled, d=d)


def _rays(benchmark, record, scene, name, backend, key, n):
    t, o, d = scene["t"], scene[key][:n], scene["d"][:n]
    o = np.ascontiguousarray(o)
    d = np.ascontiguousarray(d)
    out = (np.empty(n, np.bool_), np.empty((n, 3), F), np.empty((n, 3), F), np.empty(n, F))
    t.raycast(o, d, out=out, backend=backend)                    # warm-up
    rounds = 5 if n >= M else (50 if n >= 10_000 else 2000)
    benchmark.pedantic(t.raycast, args=(o, d), kwargs=dict(out=out, backend=backend),
                       rounds=rounds, warmup_rounds=1)
    assert out[0].all()
    return record(name, benchmark, n)


@pytest.mark.parametrize("key", ["o", "o_rand"])
def test_embree_1m_downward(benchmark, record, scene, key):
    order = "grid order" if key == "o" else "random order"
    _rays(benchmark, record, scene, f"embree 1M down rays, {order}, per ray", "embree", key, M)


@pytest.mark.parametrize("key", ["o", "o_rand"])
def test_heightfield_1m_downward(benchmark, record, scene, key):
    order = "grid order" if key == "o" else "random order"
    _rays(benchmark, record, scene, f"heightfield 1M down rays, {order}, per ray", "heightfield", key, M)


@pytest.mark.parametrize("n", [1, 100, 10_000])
def test_embree_per_call(benchmark, record, scene, n):
    _rays(benchmark, record, scene, f"embree batch of {n:>6}, per call", "embree", "o_rand", n)
    from conftest import RESULTS
    name = f"embree batch of {n:>6}, per call"
    if name in RESULTS:
        RESULTS[name] *= n                                      # ns per call, not per ray


@pytest.mark.parametrize("n", [1, 100, 10_000])
def test_heightfield_per_call(benchmark, record, scene, n):
    _rays(benchmark, record, scene, f"heightfield batch of {n:>6}, per call", "heightfield", "o_rand", n)
    from conftest import RESULTS
    name = f"heightfield batch of {n:>6}, per call"
    if name in RESULTS:
        RESULTS[name] *= n


def test_slanted_rays(benchmark, record, scene):
    """Slanted rays, 30 degrees off vertical, random azimuths, from y = 3 with a max distance
    of 8 (hits at ~3.5 m, ~2% misses): longer walks than a foot's 1.5 m ray from 0.75 m above
    the ground, which costs ~2/3 of this per ray (measured by a review)."""
    t = scene["t"]
    n = 200_000
    rng = np.random.default_rng(3)
    o = scene["o_rand"][:n].copy()
    o[:, 1] = 3.0
    az = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([0.5 * np.cos(az), np.full(n, -np.sqrt(0.75)), 0.5 * np.sin(az)], 1).astype(F)
    for be in ("embree", "heightfield"):
        t.raycast(o, d, 8.0, backend=be)
    a = t.raycast(o, d, 8.0, backend="heightfield")
    b = t.raycast(o, d, 8.0, backend="embree")
    assert np.array_equal(a.hit, b.hit)
    benchmark.pedantic(t.raycast, args=(o, d, 8.0), kwargs=dict(backend="heightfield"), rounds=10)
    record("heightfield 200k slanted rays, per ray", benchmark, n)


limit("embree 1M down rays (grid order) <= 200 ns/ray (5 M rays/s)",
      "embree 1M down rays, grid order, per ray", 200)
limit("embree 1M down rays (random order) <= 200 ns/ray (5 M rays/s)",
      "embree 1M down rays, random order, per ray", 200)
limit("heightfield 1M down rays (grid order) <= 25 ns/ray",
      "heightfield 1M down rays, grid order, per ray", 25)
limit("heightfield 1M down rays (random order) <= 25 ns/ray",
      "heightfield 1M down rays, random order, per ray", 25)
# The issue reports the heightfield path as 10-60x faster per ray than Embree (a measurement,
# not a target): these ratios are printed for comparison only.
ratio("embree / heightfield, 1M down rays, grid order",
      "embree 1M down rays, grid order, per ray", "heightfield 1M down rays, grid order, per ray")
ratio("embree / heightfield, 1M down rays, random order",
      "embree 1M down rays, random order, per ray", "heightfield 1M down rays, random order, per ray")
ratio("embree / heightfield, batch of 1 (per call)",
      "embree batch of      1, per call", "heightfield batch of      1, per call")
