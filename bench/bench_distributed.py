"""Distributed crowd speed: ``meep_ik.distributed.DistributedCrowd`` on 2 local Ray workers
against the same crowd in this process (``Crowd.update``, one core and ``parallel=True``),
humanoids playing a clip (clip mode: each frame sends clip frames, roots and in-view flags,
and fetches the output poses of 1% of the characters), the DEM as a height grid,
terrain adaptation on.

    pytest bench/bench_distributed.py --benchmark-only -s

Target (the distributed-crowd issue): the distributed frame costs no more than 1.3x the
in-process one at 1,000,000 characters on this machine.  Reports frames per second at
100,000 and 1,000,000 characters and the ratios by size (where two workers beat one process).
"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from conftest import RESULTS, note, ratio  # noqa: E402

ray = pytest.importorskip("ray")

from meep_ik import Crowd  # noqa: E402
from meep_ik.demo import walk_clip  # noqa: E402
from meep_ik.distributed import DistributedCrowd  # noqa: E402
from meep_ik.skeleton import humanoid_skeleton  # noqa: E402
from bench_crowd import ground  # noqa: E402

SK = humanoid_skeleton()
LP, LR, _ = walk_clip(SK, 120)
SIZES = [30_000, 100_000, 300_000, 1_000_000]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(_node_ip_address="127.0.0.1", num_cpus=2, include_dashboard=False,
             log_to_driver=False)
    yield
    ray.shutdown()


def scene(m):
    rng = np.random.default_rng(0)
    xz = rng.uniform(5.0, 150.0, (m, 2))
    g = ground().raycast(np.c_[xz[:, 0], np.full(m, 100.0), xz[:, 1]],
                         np.tile([0.0, -1.0, 0.0], (m, 1)))
    yaw = rng.uniform(-np.pi, np.pi, m)
    return g.point, np.c_[0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)], rng


def fill(c, m, rp, rr, clip):
    """Every character solved; (distributed) the poses of 1% come back."""
    frames = np.arange(m) % len(LP)
    if clip:
        c.clip_frames[:] = frames
        mask = np.zeros(m, bool)
        mask[::100] = True
        c.fetch = mask
    else:
        c.animated_positions[:] = LP[frames]
        c.animated_rotations[:] = LR[frames]
    c.root_positions[:] = rp
    c.root_rotations[:] = rr


@pytest.mark.parametrize("m", SIZES)
def test_in_process(benchmark, record, m):
    rp, rr, _ = scene(m)
    c = Crowd(SK, m, terrain=ground(), parallel=True)
    fill(c, m, rp, rr, False)
    c.update(1 / 60)
    benchmark.pedantic(c.update, args=(1 / 60,), rounds=5, iterations=1)
    record(f"in-process frame, parallel, {m} chars (ns/char)", benchmark, m)


@pytest.mark.parametrize("m", SIZES)
def test_distributed(benchmark, record, m):
    rp, rr, _ = scene(m)
    with DistributedCrowd(SK, m, shards=2, terrain=ground(), clip=(LP, LR)) as dc:
        fill(dc, m, rp, rr, True)
        dc.update(1 / 60)
        benchmark.pedantic(dc.update, args=(1 / 60,), rounds=5, iterations=1)
    record(f"distributed frame, 2 workers, {m} chars (ns/char)", benchmark, m)
    ns = RESULTS[f"distributed frame, 2 workers, {m} chars (ns/char)"]
    note(f"distributed {m} chars", f"{1e9 / (ns * m):.1f} frames per second")
    ratio(f"in-process parallel / distributed at {m} (>= 1: two workers win)",
          f"in-process frame, parallel, {m} chars (ns/char)",
          f"distributed frame, 2 workers, {m} chars (ns/char)",
          1 / 1.3 if m == 1_000_000 else None)
