"""Numba kernels only. Nothing here validates input: the public modules do that first."""
