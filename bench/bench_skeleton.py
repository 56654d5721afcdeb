"""Forward-kinematics speed: ``forward_kinematics`` (one njit pass over the poses) vs the
per-level numpy form it replaced (``skeleton._fk``, kept as the tests' bitwise reference),
on the built-in 21-bone humanoid, for 1 and 10,000 poses, in one run.

    pytest bench/bench_skeleton.py --benchmark-only -s

No issue sets a target; the ratios are printed for the record.  Both sides get the same
float64 inputs; the njit side includes its wrapper's checks and conversions (what a caller
pays), the numpy side only the per-level loop.
"""
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from conftest import ratio  # noqa: E402

from meep_ik.skeleton import (  # noqa: E402
    _depths, _fk, _levels, forward_kinematics, humanoid_skeleton, warmup,
)


def _poses(m):
    return "1 pose" if m == 1 else f"{m:,} poses"


@pytest.fixture(scope="module", params=[1, 10_000], ids=_poses)
def poses(request):
    warmup()
    m = request.param
    sk = humanoid_skeleton()
    rng = np.random.default_rng(0)
    lp = np.broadcast_to(sk.rest_positions, (m, len(sk), 3)).astype(np.float32).copy()
    q = rng.normal(size=(m, len(sk), 4))
    lr = (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)
    return m, sk, lp, lr


def test_forward_kinematics(benchmark, record, poses):
    m, sk, lp, lr = poses
    forward_kinematics(sk.parents, lp, lr)
    benchmark.pedantic(forward_kinematics, args=(sk.parents, lp, lr), rounds=200 if m == 1 else 10,
                       warmup_rounds=1)
    record(f"forward kinematics, humanoid, {_poses(m)} [njit], per pose", benchmark, m)


def test_per_level_numpy(benchmark, record, poses):
    m, sk, lp, lr = poses
    parents = np.asarray(sk.parents, np.int64)
    levels = _levels(_depths(parents))
    args = (parents, levels, lp.astype(np.float64), lr.astype(np.float64), np.zeros((m, 1, 3)),
            np.tile([0.0, 0.0, 0.0, 1.0], (m, 1, 1)))
    benchmark.pedantic(_fk, args=args, rounds=200 if m == 1 else 10, warmup_rounds=1)
    record(f"forward kinematics, humanoid, {_poses(m)} [per-level numpy], per pose", benchmark,
           m)


for _m in (1, 10_000):
    ratio(f"forward kinematics, {_poses(_m)}: per-level numpy / njit (report only)",
          f"forward kinematics, humanoid, {_poses(_m)} [per-level numpy], per pose",
          f"forward kinematics, humanoid, {_poses(_m)} [njit], per pose")
