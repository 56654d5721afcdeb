"""Shared benchmark plumbing: record ns per item, print ratios measured in the same run.

Benchmarks call ``record(name, benchmark, items)`` after ``benchmark(...)``; ratios declared
with ``ratio(label, slow, fast, target)`` are printed in the terminal summary, so a run shows
side by side what the issue's targets compare (machines here are shared and noisy: compare
figures from one run only).
"""
import pytest

RESULTS = {}
RATIOS = []
LIMITS = []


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
