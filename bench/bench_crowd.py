"""Crowd frame speed: :meth:`meep_ik.crowd.Crowd.update` for humanoids with 2BIK + 1BSA on
both feet, forward kinematics of the animated pose included, on the real elevation model
(matplotlib's Jacksboro DEM, 0.5 m cells) as a height grid and as an Embree mesh; the
pure-Python reference frame for the ratio; the split per stage; table memory per character.

    pytest bench/bench_crowd.py --benchmark-only -s

Targets (the crowd-frame issue): <= 200 ns per character on one core on the height grid;
``parallel=True`` >= 1.7x serial on 2 cores; <= 1 us per character on the mesh.  The
terrain-adapted frame (``Crowd(adaptation=Adaptation())``) with every option on costs
<= 1.5x the crowd frame without them, Meep's (the terrain-adaptation issue); the line
against ``Adaptation.off()`` (the placement alone) is reported too.
"""
import os
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from conftest import RESULTS, limit, note, ratio  # noqa: E402

from meep_ik import Adaptation, Terrain  # noqa: E402
from meep_ik._kernels import crowd as K  # noqa: E402
from meep_ik._kernels.heightfield import hf_raycast  # noqa: E402
from meep_ik.crowd import Crowd  # noqa: E402
from meep_ik.reference.crowd import crowd_frame  # noqa: E402
from meep_ik.skeleton import humanoid_skeleton  # noqa: E402

_GROUND = {}


def ground(backend="heightfield"):
    if backend not in _GROUND:
        from matplotlib import cbook
        dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
        h = (dem - dem.min()) * (0.5 / 74.5)
        _GROUND[backend] = Terrain.from_heightfield(h, spacing=0.5, backend=backend)
    return _GROUND[backend]


def crowd(m, terrain, parallel=False, seed=0, adaptation=None):
    """m humanoids at random places and headings, standing on the ground, random poses near
    rest (the legs a little bent), README's contact settings; Meep's frame unless an
    ``adaptation`` is given."""
    rig = humanoid_skeleton()
    cr = Crowd(rig, m, terrain=terrain, parallel=parallel, adaptation=adaptation)
    rng = np.random.default_rng(seed)
    xz = rng.uniform(5.0, 150.0, (m, 2))
    top = ground().raycast(np.column_stack([xz[:, 0], np.full(m, 100.0), xz[:, 1]]),
                           np.tile([0.0, -1.0, 0.0], (m, 1)))
    cr.root_positions[:] = np.column_stack([xz[:, 0], top.point[:, 1] + rng.uniform(-0.05, 0.1, m),
                                            xz[:, 1]])
    yaw = rng.uniform(0, 2 * np.pi, m)
    cr.root_rotations[:] = np.column_stack([0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)])
    q = np.tile(rig.rest_rotations, (m, 1, 1))
    q[..., :3] += rng.normal(0, 0.05, q[..., :3].shape).astype(np.float32)
    cr.animated_rotations[:] = q / np.linalg.norm(q, axis=2, keepdims=True)
    if adaptation is None:
        for t in (cr.two_bone, cr.one_bone):
            t.offset = 0.06
            t.distance_max = 0.3
    cr.update(1 / 60)
    return cr


@pytest.mark.parametrize("m", [10_000, 100_000])
def test_crowd_frame(benchmark, record, m):
    cr = crowd(m, ground())
    benchmark(cr.update)
    record(f"crowd frame, heightfield, {m} chars (ns/char)", benchmark, m)
    assert cr.results.two_bone_written.mean() > 0.5
    limit(f"crowd frame {m} chars, one core", f"crowd frame, heightfield, {m} chars (ns/char)", 200)


@pytest.mark.parametrize("options", ["all", "off"])
def test_crowd_frame_adapted(benchmark, record, options):
    """The terrain-adapted frame (hips, foot locks, ground-relative feet, knee damping) and
    the same frame with every option off (ground-relative placement alone)."""
    m = 10_000
    ad = Adaptation() if options == "all" else Adaptation.off()
    cr = crowd(m, ground(), adaptation=ad)
    benchmark(cr.update, 1 / 60)
    record(f"adapted crowd frame, options {options}, {m} chars (ns/char)", benchmark, m)
    assert cr.results.two_bone_written.mean() > 0.5
    if options == "all":
        assert cr.results.planted.any() and cr.results.hip_drop.any()
    # the crowd frame without the options is Meep's (the target's line); Adaptation.off()
    # keeps one of them, the ground-relative placement with its one vertical ray per foot
    ratio("crowd frame without adaptation / with every option (target: <= 1.5x slower)",
          f"crowd frame, heightfield, {m} chars (ns/char)",
          f"adapted crowd frame, options all, {m} chars (ns/char)", 1 / 1.5)
    ratio("adapted frame, placement only / every option",
          f"adapted crowd frame, options off, {m} chars (ns/char)",
          f"adapted crowd frame, options all, {m} chars (ns/char)")


def test_crowd_frame_parallel(benchmark, record):
    m = 100_000
    cr = crowd(m, ground(), parallel=True)
    benchmark(cr.update)
    record(f"crowd frame, heightfield, {m} chars, parallel (ns/char)", benchmark, m)
    ratio("crowd frame parallel / serial (100k)", f"crowd frame, heightfield, {m} chars (ns/char)",
          f"crowd frame, heightfield, {m} chars, parallel (ns/char)", 1.7)


def test_crowd_frame_mesh(benchmark, record):
    m = 10_000
    cr = crowd(m, ground("embree"))
    benchmark(cr.update)
    record(f"crowd frame, Embree mesh, {m} chars (ns/char)", benchmark, m)
    limit("crowd frame on the DEM as a mesh", f"crowd frame, Embree mesh, {m} chars (ns/char)", 1000)


def test_reference_frame(benchmark, record):
    m = 20
    cr = crowd(m, ground())
    benchmark.pedantic(crowd_frame, args=(cr,), rounds=3, iterations=1)
    record("reference frame (pure Python), 20 chars (ns/char)", benchmark, m)
    ratio("crowd frame vs the pure-Python reference frame",
          "reference frame (pure Python), 20 chars (ns/char)",
          "crowd frame, heightfield, 10000 chars (ns/char)")


def test_stage_split(benchmark, record):
    """The frame's stages timed one by one on one 10k chunk (the frame runs them per 256)."""
    m = 10_000
    cr = crowd(m, ground())
    ter, t, rig = cr.terrain, cr._t, cr._rig
    up, sc = np.array(cr.up), cr._scratch(1, m)
    n = 2 * m
    eps, soft = np.float32(cr.eps), np.float32(cr.soften)
    act, lp, lr = t["active"], t["animated_positions"], t["animated_rotations"]
    stages = {
        "check + in-view": lambda: K.check_frame(t["in_view"], m, lp, lr, t["root_positions"],
                                                 t["root_rotations"], rig, cr._p2, cr._p1,
                                                 t["axis"], t["default_axis"], act),
        "FK": lambda: K.stage_fk(0, m, 0, act, lp, lr, t["root_positions"],
                                 t["root_rotations"], rig, sc),
        "ray-1 setup": lambda: K.stage_a(0, m, 0, act, rig, cr._p2, cr._p1, up, sc),
        "ray 1 (2 per char)": lambda: hf_raycast(ter._heights, ter._grid, sc.r1o[0], sc.r1d[0],
                                                 sc.r1m[0], sc.r1hit[0], sc.r1pt[0], sc.r1n[0],
                                                 sc.r1t[0]),
        "ray-2 setup": lambda: K.stage_b(0, m, 0, rig, up, sc),
        "ray 2 (2 per char)": lambda: hf_raycast(ter._heights, ter._grid, sc.r2o[0], sc.r2d[0],
                                                 sc.r2m[0], sc.r2hit[0], sc.r2pt[0], sc.r2n[0],
                                                 sc.r2t[0]),
        "contacts + 2BIK + limits": lambda: K.stage_c(0, m, 0, act, lr, rig, cr._p1, cr._p2,
                                                      up, eps, soft, sc, t["res"]),
        "leg FK + 1BSA": lambda: K.stage_d(0, m, 0, act, lp, lr, t["root_rotations"], rig,
                                           cr._p1, cr._p2, t["axis"], t["default_axis"], up,
                                           sc, t["res"]),
        "write-back": lambda: K.stage_e(0, m, 0, act, lp, lr, rig, sc, t["pose_positions"],
                                        t["pose_rotations"], t["res"]),
    }
    assert sc.r1o.shape[1] == n

    def run_all():
        for f in stages.values():
            f()

    benchmark(run_all)
    record("crowd stages one by one, 10k chars (ns/char)", benchmark, m)
    for name, f in stages.items():
        f()
        best = min(_timed(f) for _ in range(7))
        RESULTS[f"  stage: {name} (ns/char)"] = best * 1e9 / m
    note("crowd table memory", f"{cr.table_bytes():.0f} bytes per character "
         f"(+ {_scratch_bytes(cr._scratch(1, K.CHUNK)) / 1e3:.0f} kB scratch per worker)")


def _timed(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def _scratch_bytes(sc):
    return sum(a.nbytes for a in sc)
