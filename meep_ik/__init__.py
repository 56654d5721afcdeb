"""meep_ik: inverse-kinematics solvers for games and crowd simulation.

Float32 everywhere by default; positions are ``(n, 3)``, quaternions ``(n, 4)`` in
x, y, z, w order; solvers write into caller-owned buffers.
"""
__version__ = "0.1.0.dev0"
