"""The terrain contact step shared by the solvers (SEMANTICS.md section 4), batched.

For N items (a bone C and its parent A, e.g. a foot and its shin), two raycast passes,
each one batched call for all items:

1. Ray 1 from A toward C finds the ground.  It reaches past C by
   ``reach = max(distance[1], 1) * limb + |offset|`` so a hovering bone still finds the
   ground under it -- whenever the limb is within about ``acos(distance[1])`` of the ground
   normal (84 degrees for the default ``(0, 0.1)``); a flatter limb may miss (no hit).
2. Ray 2 starts above C along the ray-1 normal -- ``depth + limb`` above C, ``depth`` being how
   far C lies below the ray-1 contact plane -- and goes back down along the normal: it refines
   the contact on uneven ground and finds the surface over a bone that penetrates it by a full
   limb length or more.  When ray 2 misses, ray 1's contact is kept.

Per item the step returns the contact point (surface point + ``offset`` metres along the
normal), the unit normal, a hit mask and an influence in [0, 1]:
``hover = dot(C - surface, normal) - offset``, normalised by the limb length; influence 1
at or below ``distance[0]`` (a penetrating bone, hover < 0, always gets 1), 0 at or above
``distance[1]``, linear in between.  No ray-1 hit: ``hit`` False and influence 0, so a solver
blending by influence leaves that bone exactly as it was.

The step knows nothing about rotations: 1BSA uses the normal, 2BIK the point.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import _validate as V
from ._kernels import one_bone as _K
from .terrain import Terrain

__all__ = ["Contacts", "terrain_contacts"]


class Contacts(NamedTuple):
    """Per item: contact point (+ offset), unit normal, ray-1 hit, influence."""
    point: np.ndarray      # (n, 3)
    normal: np.ndarray     # (n, 3)
    hit: np.ndarray        # (n,) bool
    influence: np.ndarray  # (n,)


def _per_item(name, x, n, dt, minimum=None):
    """A scalar or an (n,) array -> a C-contiguous (n,) array of dtype ``dt`` (input only)."""
    if isinstance(x, np.ndarray) and x.ndim > 0:
        V.array(name, x, (n,), dt)
        a = x
    else:
        if isinstance(x, np.ndarray):
            x = x.item()
        V.real(name, x)
        a = np.full(n, x, dt)
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")
    if minimum is not None and (a < minimum).any():
        raise ValueError(f"{name}: expected values >= {minimum}, got min {a.min()}")
    return a


def _up_axis(up, terrain):
    """The unit up as three floats; a heightfield terrain (heights along y) needs an up with
    a +y component (with one along x or z only, its ground could face no up at all).  Plain
    float arithmetic: this runs on every call (~1 us, numpy's would be ~5)."""
    try:
        if isinstance(up, np.ndarray):
            up = up.tolist()
        x, y, z = (float(c) for c in up)
    except (TypeError, ValueError):
        raise TypeError(f"up: expected 3 numbers, got {up!r}") from None
    ln = math.sqrt(x * x + y * y + z * z)
    if not (ln > 0.0 and math.isfinite(ln)):
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}")
    if not y > 0.0 and getattr(terrain, "is_heightfield", False):
        raise ValueError(f"up: a heightfield terrain has its heights along +y, so up needs a +y "
                         f"component; pass e.g. up=(0, 1, 0), or build Z-up ground with "
                         f"Terrain.from_mesh, got {up!r}")
    return x / ln, y / ln, z / ln


def terrain_contacts(terrain, parent_positions, bone_positions, limb_lengths, offset=0.0,
                     distance=(0.0, 0.1), out=None, backend=None, up=(0.0, 1.0, 0.0)):
    """Batched two-raycast contact step.

    ``parent_positions``, ``bone_positions``: (n, 3) float32 (or both float64) world positions
    of A and C.  ``limb_lengths``: scalar or (n,) > 0, the length that ``distance`` is
    normalised by (for 1BSA the parent -> bone length, for 2BIK the whole limb).  ``offset``:
    metres along the normal, scalar or (n,).  ``distance``: ``(min, max)``, each a scalar or
    (n,), 0 <= min <= max.  ``out``: optional ``(point, normal, hit, influence)`` buffers
    ((n, 3), (n, 3), bool (n,), (n,) in the positions' dtype), else new arrays.  ``up``: the
    world up axis (any length): ground faces it (a hit whose normal points away from it is no
    contact), a zero parent -> bone vector casts ray 1 straight down it, and an item without
    contact gets it as normal; with a heightfield terrain it needs a +y component (ValueError
    otherwise).  A bone under the ground (up to a limb length) is found by ray 1 from its
    parent, so the parent must be above the ground: with it under the surface too, ray 1
    meets nothing and the item gets no contact (influence 0).
    Returns :class:`Contacts`.  Cost: two ``Terrain.raycast`` calls plus ~10 ns per item.
    """
    return _contacts(terrain, parent_positions, bone_positions, limb_lengths, offset, distance,
                     out, backend, up, "out")


def _contacts(terrain, parent_positions, bone_positions, limb_lengths, offset, distance, out,
              backend, up, out_name):
    """:func:`terrain_contacts`, its ``out`` named ``out_name`` in errors."""
    if not isinstance(terrain, Terrain):
        raise TypeError(f"terrain: expected a meep_ik.Terrain, got {type(terrain).__name__}")
    dt, n = V.point_pair("parent_positions", parent_positions, "bone_positions", bone_positions)
    ux, uy, uz = _up_axis(up, terrain)
    for name, a in (("parent_positions", parent_positions), ("bone_positions", bone_positions)):
        V.finite(name, a)
    limb = _per_item("limb_lengths", limb_lengths, n, dt)
    if (limb <= 0).any():
        raise ValueError("limb_lengths: expected values > 0 (distance is normalised by them)")
    off = _per_item("offset", offset, n, dt)
    if not (isinstance(distance, (tuple, list)) and len(distance) == 2):
        raise TypeError("distance: expected a pair (min, max) of numbers or (n,) arrays")
    dmin = _per_item("distance[0]", distance[0], n, dt, minimum=0.0)
    dmax = _per_item("distance[1]", distance[1], n, dt, minimum=0.0)
    if (dmax < dmin).any():
        raise ValueError("distance: expected min <= max")
    if out is None:
        out = Contacts(np.empty((n, 3), dt), np.empty((n, 3), dt), np.empty(n, np.bool_),
                       np.empty(n, dt))
    else:
        if not isinstance(out, tuple) or len(out) != 4:
            raise TypeError(f"{out_name}: expected a tuple (point, normal, hit, influence) of "
                            "arrays")
        out = Contacts(*out)
        names = [f"{out_name}.{f}" for f in Contacts._fields]
        V.array(names[0], out.point, (n, 3), dt, writable=True)
        V.array(names[1], out.normal, (n, 3), dt, writable=True)
        V.array(names[2], out.hit, (n,), np.bool_, writable=True)
        V.array(names[3], out.influence, (n,), dt, writable=True)
        V.no_alias(list(zip(names, out)),
                   [("parent_positions", parent_positions), ("bone_positions", bone_positions),
                    ("limb_lengths", limb), ("offset", off), ("distance[0]", dmin),
                    ("distance[1]", dmax)])
    if n == 0:
        return out
    # how far past the bone the rays look: enough for the fade-out band and the offset
    reach = (np.maximum(dmax, 1.0) * limb + np.abs(off)).astype(dt)
    o1 = np.empty((n, 3), dt)
    d1 = np.empty((n, 3), dt)
    m1 = np.empty(n, dt)
    _K.contact_ray1(parent_positions, bone_positions, reach, o1, d1, m1, ux, uy, uz)
    r1 = terrain.raycast(o1, d1, m1, backend=backend)
    o2 = np.empty((n, 3), dt)
    d2 = np.empty((n, 3), dt)
    m2 = np.empty(n, dt)
    _K.contact_ray2(bone_positions, limb, reach, r1.hit, r1.point, r1.normal, o2, d2, m2, ux,
                    uy, uz)
    r2 = terrain.raycast(o2, d2, m2, backend=backend)
    _K.contact_finish(bone_positions, limb, off, dmin, dmax, r1.hit, r1.point, r1.normal,
                      r2.hit, r2.point, r2.normal, out.point, out.normal, out.hit, out.influence,
                      ux, uy, uz)
    return out
