"""Shared benchmark plumbing: record ns per item, print ratios measured in the same run.

Benchmarks call ``record(name, benchmark, items)`` after ``benchmark(...)``; ratios declared
with ``ratio(label, slow, fast, target)`` are printed in the terminal summary, so a run shows
side by side what the issue's targets compare (machines here are shared and noisy: compare
figures from one run only).  Two machine-speed probes, at the start and the end of the run,
are printed with them (see ``_probe``).
"""
import time

import numpy as np
import pytest
from numba import njit

from meep_ik._kernels._llvm import fma

RESULTS = {}
RATIOS = []
LIMITS = []
PROBES = []
NOTES = []


# Machine-speed probes, run at the start and the end of the session and printed with the
# summary: these machines are shared and their speed drifts by 10-30% between runs, so an
# absolute target read next to them says whether a miss is the code or the moment.
@njit(cache=True)
def _dependent_fmas(n, x):
    """n fused multiply-adds, each waiting for the last: the core clock (4-cycle latency)."""
    for _ in range(n):
        x = fma(x, np.float32(0.9999999), np.float32(1e-7))
    return x


@njit(cache=True)
def _streaming_fmas(a, reps):
    """SIMD multiply-adds over an L1-resident array: the FP throughput this core gets now
    (halved when another tenant shares it)."""
    for _ in range(reps):
        for i in range(a.shape[0]):
            a[i] = fma(a[i], np.float32(0.9999999), np.float32(1e-7))


def _probe(when):
    x = np.float32(1.0)
    a = np.ones(4096, np.float32)
    _dependent_fmas(10, x)
    _streaming_fmas(a, 1)
    lat = min(_timed(_dependent_fmas, 2_000_000, x) for _ in range(5)) / 2_000_000
    thr = min(_timed(_streaming_fmas, a, 500) for _ in range(5)) / (500 * a.shape[0])
    PROBES.append((when, lat * 1e9, thr * 1e9))


def _timed(f, *args):
    t = time.perf_counter()
    f(*args)
    return time.perf_counter() - t


@pytest.fixture(scope="session", autouse=True)
def machine_probe():
    _probe("start")
    yield
    _probe("end")


def _ns_per_item(benchmark, items):
    stats = benchmark.stats
    if stats is None:  # --benchmark-disable
        return None
    return stats.stats.min * 1e9 / items


@pytest.fixture
def record():
    def _record(name, benchmark, items):
        ns = _ns_per_item(benchmark, items)
        if ns is not None:
            RESULTS[name] = ns
        return ns
    return _record


def ratio(label, slow, fast, target=None):
    """Declare that RESULTS[slow] / RESULTS[fast] should be >= target (None: report only)."""
    RATIOS.append((label, slow, fast, target))


def limit(label, name, max_ns):
    """Declare that RESULTS[name] (ns per item) should be <= max_ns."""
    LIMITS.append((label, name, max_ns))


def note(label, text):
    """A line printed with the summary (a figure that is not ns per item)."""
    NOTES.append((label, text))


def pytest_terminal_summary(terminalreporter):
    if not RESULTS:
        return
    w = terminalreporter.write_line
    w("")
    w("meep_ik benchmark summary (min over rounds; ns per item)")
    for name, ns in RESULTS.items():
        w(f"  {name:<58s} {ns:14.2f} ns")
    for label, slow, fast, target in RATIOS:
        if slow in RESULTS and fast in RESULTS:
            r = RESULTS[slow] / RESULTS[fast]
            verdict = "" if target is None else f"  (target >= {target}x: {'ok' if r >= target else 'MISSED'})"
            w(f"  ratio {label:<52s} {r:10.1f}x{verdict}")
    for label, name, max_ns in LIMITS:
        if name in RESULTS:
            v = RESULTS[name]
            w(f"  limit {label:<52s} {v:10.2f} ns (target <= {max_ns}: {'ok' if v <= max_ns else 'MISSED'})")
    for label, text in NOTES:
        w(f"  {label:<58s} {text}")
    for when, lat, thr in PROBES:
        w(f"  machine probe at {when:<5s}: dependent fma {lat:.3f} ns (~{4 / lat:.1f} GHz), "
          f"streaming fma {thr * 1e3:.1f} ps per float")
