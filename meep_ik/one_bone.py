"""One-bone surface alignment (1BSA): turn bones so a bone-local axis meets a surface normal.

A foot on a slope: each bone is rotated by the shortest arc (no twist about the normal) that
takes its bone-local ``axis`` onto the contact ``normal``, exact for every starting angle from
0 to 180 degrees (after a full-strength solve within the limit, the angle left is <= 1e-4 rad;
measured ~2e-6).  The correction is clamped to ``limit`` radians (a larger one stops exactly
at the limit), then blended by ``strength * influence`` with a unit-length, shortest-path
slerp: ``slerp(current, aligned, strength * influence)``.

Exactly opposite axis and normal have no unique shortest arc: the half turn is about
``e x axis_world``, ``e`` the world axis least aligned with ``axis_world`` (the rule of
``meep_ik._kernels.quat.v_any_perpendicular``).

* :func:`align_bones` -- the batched solver (serial, or ``parallel=True`` with the same bits).
* :func:`align_bones_to_terrain` -- the ECS flow: the two-raycast contact step
  (:func:`meep_ik.contact.terrain_contacts`) then :func:`align_bones` with its influence;
  bones whose ray finds no ground are left exactly as they were.
* :func:`warmup` -- compile / load every kernel up front.

Full-weight bones whose correction is within the limit (a foot in contact at strength 1:
the common case) take an exact-arc path with no angle polynomials; the rest take the angle
path.  Both agree to float32 rounding, and a bone's path depends only on its own values.
Bones go through the kernel 256 at a time: a group whose active bones all take the exact arc
runs only that path, a group of partial weights only the angle path, and a group that mixes
full-weight bones with partial-weight or clamped ones runs both (~25% more than the angle
path alone; bones of weight 0 mix with either).  A shared axis along a coordinate axis
(``(0, 1, 0)``, ``(0, 0, -1)``, any sign or length) is solved in each bone's own frame, its
own compiled variant: the normal is turned into the bone's frame instead of the axis into
the world's, so the arc's rotation axis is exactly perpendicular to the bone axis with no
fix-up and the delta has an exact zero, ~4-10% faster (see ``meep_ik._kernels.one_bone``).
It agrees with the general path to float32 rounding (the same shortest arc, rounded
differently: ~1e-7, more near 180 degrees, where the arc's axis is ill-conditioned).

Cost (one core of this project's shared 2-core Xeon, ``bench/bench_one_bone.py``, noisy by
+-15%): 100,000 bones take ~1.8-2.0 ns per bone with a shared (0, 1, 0) axis at full weight
(exact arcs; up to ~2.2 while another tenant loads the machine), ~2.3-2.4 ns at partial
weight (the angle path), ~3.0 ns with per-bone axes / limits at full weight, ~3.3 ns with
per-bone partial weights, ~3.9 ns when every group mixes both paths, ~4 ns with parent
rotations too; ~5 us per call (argument checks); ~2,600x the pure-Python reference.  A 100k
batch (4.4 MB; 6.4 MB with per-bone inputs) lives in L3 here: only reading its inputs and
writing the output costs ~1.4-1.5 ns per bone (~2.2 with per-bone inputs), the floor the
bench prints next to these; a batch that stays in L2 (16k bones) costs ~1.7 ns per bone
with the shared axis, the arithmetic alone.
"""
from __future__ import annotations

import math

import numpy as np

from . import _threads
from . import _validate as V
from ._kernels import heightfield as _HK
from ._kernels import one_bone as _K
from .contact import Contacts, _contacts

__all__ = ["align_bones", "align_bones_to_terrain", "warmup"]

_F32_EXP = np.uint32(0x7F800000)


def _all_finite(name, a):
    """Reject NaN/inf with one vectorised pass over the float32 bits (no temporary array)."""
    if _HK.any_nonfinite_bits(a.view(np.uint32), _F32_EXP):
        raise ValueError(f"{name}: contains NaN or inf; pass finite values")


def _scalar_or_array(name, x, n, lo=None, hi=None):
    """A number (returned as np.float32) or a float32 C-contiguous (n,) array (returned as is)."""
    if type(x) is float and (lo is None or x >= lo) and (hi is None or x <= hi) \
            and x - x == 0.0:                     # the common case, checked first (inf, NaN fail)
        return np.float32(x)
    if isinstance(x, np.ndarray) and x.ndim > 0:
        V.array(name, x, (n,), np.float32)
        # one SIMD pass for the common, valid case (the numpy checks below cost ~0.4 ns per
        # bone on a 100k batch of per-bone weights and limits); they name the error otherwise
        if _K.all_in_range(x, np.float32(-np.inf if lo is None else lo),
                           np.float32(np.inf if hi is None else hi)):
            return x
        _all_finite(name, x)
        if lo is not None and (x < lo).any():
            raise ValueError(f"{name}: expected values >= {lo}, got min {x.min()}")
        if hi is not None and (x > hi).any():
            raise ValueError(f"{name}: expected values <= {hi}, got max {x.max()}")
        return x
    if isinstance(x, np.ndarray):
        x = x.item()
    return np.float32(V.real(name, x, minimum=lo, maximum=hi))


def align_bones(rotations, axes, normals, strength=1.0, influence=None, limit=math.pi, *,
                parent_rotations=None, out=None, parallel=False):
    """Batched 1BSA.  Writes and returns ``out`` (default: ``rotations``, in place).

    ``rotations``: (n, 4) float32 unit quaternions (x, y, z, w): world rotations, or local
    ones when ``parent_rotations`` (n, 4) world rotations of the parents are given (then the
    alignment happens in world space and the new local rotation is written).  They are used
    as unit (the unit-quaternion rotation formula; the output renormalised to first order):
    a norm off by d leaves up to ~2d rad of misalignment, and far-from-unit rotations give
    meaningless, finite results.
    ``axes``: bone-local unit axis, (3,) for all bones or (n, 3) (only its direction counts;
    a shared coordinate axis such as (0, 1, 0) takes a faster variant, see above).
    ``normals``: (n, 3) world contact normals (any length; see below for what counts as zero
    or too long).
    ``strength`` in [0, 1], ``influence`` in [0, 1] (default 1), ``limit`` >= 0 radians: each
    a number or a float32 (n,) array.
    A bone with weight 0, a zero axis or normal (squared length <= 1e-12, or, but for a
    shared coordinate axis, ``|axis|^3 |normal| <= 1e-12``), NaN / inf in its rotation,
    axis, normal or parent rotation, or vectors so long that float32 products would
    overflow (a world axis of squared length >= 1e9, e.g. a rotation of norm ~178, or
    |axis|^2 |normal|^2 >= 1e18; for a shared coordinate axis: a rotation of norm >= ~178,
    or the normal turned into the bone's frame of squared length >= 1e18) is left
    bit-for-bit unchanged (checked per bone inside the kernel, at no extra pass over memory;
    a NaN / inf strength, influence or limit is a ValueError).
    ``out``: (n, 4) float32, ``rotations`` itself (in place, the default) or a buffer that
    shares no memory with any input.  ``parallel``: threads over chunks of 2,048 bones;
    bit-identical to serial; worth it only for large batches on otherwise idle cores.
    Every check (types, shapes, ranges, aliasing) runs before anything is written.
    """
    par = _threads.parallel(parallel)
    st, inf, lim, out, inplace = _check_align(rotations, axes, normals, strength, influence,
                                              limit, parent_rotations, out)
    weight = _weight(st, inf)
    if rotations.shape[0] == 0:
        return out
    kernel, axes = _K.kernel_for(axes, par)
    kernel(rotations, parent_rotations, axes, normals, weight, lim, out, inplace)
    return out


def _check_align(rotations, axes, normals, strength, influence, limit, parent_rotations, out):
    """Every check of :func:`align_bones`; returns ``(strength, influence, limit, out, inplace)``."""
    V.array("rotations", rotations, (None, 4), np.float32)
    n = rotations.shape[0]
    if isinstance(axes, np.ndarray) and axes.ndim == 1:
        V.array("axes", axes, (3,), np.float32)
    else:
        V.array("axes", axes, (n, 3), np.float32)
    V.array("normals", normals, (n, 3), np.float32)
    if parent_rotations is not None:
        V.array("parent_rotations", parent_rotations, (n, 4), np.float32)
    st = _scalar_or_array("strength", strength, n, 0.0, 1.0)
    inf = None if influence is None else _scalar_or_array("influence", influence, n, 0.0, 1.0)
    lim = _scalar_or_array("limit", limit, n, 0.0)
    # in place (no out): the errors name rotations, the array the caller passed (review)
    oname = "rotations" if out is None else "out"
    if out is None:
        out = rotations
    V.array(oname, out, (n, 4), np.float32, writable=True)
    # the same memory under another array object counts as in place (ctypes costs ~1.3 us
    # a call, so only asked when one of the two is a view: arrays that own their data and
    # are distinct never share it)
    inplace = out is rotations or (n > 0 and (out.base is not None or rotations.base is not None)
                                   and out.ctypes.data == rotations.ctypes.data)
    inputs = [("axes", axes), ("normals", normals), ("parent_rotations", parent_rotations)]
    for name, a in (("strength", st), ("influence", inf), ("limit", lim)):
        if isinstance(a, np.ndarray):
            inputs.append((name, a))
    if not inplace:
        inputs.append(("rotations", rotations))
    V.no_alias([(oname, out)], inputs)
    return st, inf, lim, out, inplace


def _weight(st, inf):
    """strength * influence (an array only when one of them is)."""
    if inf is None:
        return st
    if isinstance(st, np.ndarray) or isinstance(inf, np.ndarray):
        return np.multiply(st, inf, dtype=np.float32)
    return np.float32(st * inf)


def align_bones_to_terrain(terrain, rotations, axes, parent_positions, bone_positions,
                           limb_lengths, *, offset=0.0, distance=(0.0, 0.1), strength=1.0,
                           limit=math.pi, parent_rotations=None, out=None, contacts=None,
                           parallel=False, backend=None, up=(0.0, 1.0, 0.0)):
    """The 1BSA flow of SEMANTICS.md section 4: contact step, then :func:`align_bones`.

    Positions are float32 (n, 3) (or both float64) world positions of each bone's parent (A)
    and the bone (C);
    ``limb_lengths`` normalises ``distance`` (e.g. ``|C - A|``).  Bones whose ray 1 misses
    get influence 0 and stay exactly as they were.  ``contacts``: optional
    ``(point, normal, hit, influence)`` buffers for the contact step.  ``up``: the world up
    axis of the contact step (see :func:`~meep_ik.contact.terrain_contacts`).  Returns
    ``(out, contacts)``.  Every check, of the alignment arguments too, runs before the contact
    step writes anything.
    """
    par = _threads.parallel(parallel)        # checked before the contact step writes
    V.array("rotations", rotations, (None, 4), np.float32)
    n = rotations.shape[0]
    if isinstance(parent_positions, np.ndarray) and parent_positions.ndim == 2 \
            and parent_positions.shape[0] != n:
        raise ValueError(f"rotations: has {n} rows but parent_positions has "
                         f"{parent_positions.shape[0]}; pass one row per bone")
    # the alignment's checks up front (normals and influence come from the contact step)
    st, _, lim, out, inplace = _check_align(rotations, axes, np.zeros((n, 3), np.float32),
                                            strength, None, limit, parent_rotations, out)
    # what the alignment writes must not be what the contact step reads (it was accepted,
    # and the rotations overwrote the caller's positions; found by a review)
    V.no_alias([("out" if out is not rotations else "rotations", out)],
               [(k, a) for k, a in (("parent_positions", parent_positions),
                                    ("bone_positions", bone_positions),
                                    ("limb_lengths", limb_lengths), ("offset", offset))
                if isinstance(a, np.ndarray)])
    if isinstance(contacts, tuple) and all(isinstance(a, np.ndarray) for a in contacts):
        # (the contact step writes these before the alignment reads its own inputs)
        V.no_alias([(f"contacts.{f}", a) for f, a in zip(Contacts._fields, contacts)],
                   [("rotations", rotations), ("out", out), ("axes", axes),
                    ("parent_rotations", parent_rotations)]
                   + [(k, a) for k, a in (("strength", st), ("limit", lim))
                      if isinstance(a, np.ndarray)])
    c = _contacts(terrain, parent_positions, bone_positions, limb_lengths, offset, distance,
                  contacts, backend, up, "contacts")
    normals = c.normal if c.normal.dtype == np.float32 else c.normal.astype(np.float32)
    infl = c.influence if c.influence.dtype == np.float32 else c.influence.astype(np.float32)
    if n > 0:
        kernel, axes = _K.kernel_for(axes, par)
        kernel(rotations, parent_rotations, axes, normals, _weight(st, infl), lim, out, inplace)
    return out, Contacts(*c)


def warmup():
    """Compile (or load from numba's disk cache) the 1BSA kernels for the common argument
    kinds -- a shared y axis or per-bone axes, scalar or per-bone weights and limits, with
    and without parents; a shared axis along no coordinate axis without parents; in place
    or not, serial and parallel -- and the contact kernels.  Other combinations (a shared x
    or z axis among them: each coordinate axis is its own compiled variant) compile on
    first use, ~5 s each, then come from the disk cache."""
    q = np.array([[0.0, 0.0, 0.0, 1.0]], np.float32)
    a1 = np.array([0.0, 1.0, 0.0], np.float32)
    ag = np.array([0.6, 0.8, 0.0], np.float32)
    an = a1[None, :].copy()
    nrm = np.array([[0.0, 0.0, 1.0]], np.float32)
    w = np.ones(1, np.float32)
    for par in (False, True):
        for axes, s, lim, parents in ((a1, 1.0, math.pi, None), (ag, 1.0, math.pi, None),
                                      (a1, w, math.pi, None), (ag, w, math.pi, None),
                                      (an, w, w, None), (a1, 1.0, math.pi, q), (a1, w, math.pi, q),
                                      (an, w, w, q)):
            align_bones(q.copy(), axes, nrm, s, None, lim, parent_rotations=parents, parallel=par)
            align_bones(q, axes, nrm, s, None, lim, parent_rotations=parents,
                        out=np.empty_like(q), parallel=par)
    from .terrain import Terrain, warmup as _terrain_warmup
    _terrain_warmup()
    t = Terrain.from_heightfield(np.zeros((2, 2), np.float32), 1.0)
    p = np.array([[0.5, 1.0, 0.5]], np.float32)
    b = np.array([[0.5, 0.1, 0.5]], np.float32)
    align_bones_to_terrain(t, q.copy(), a1, p, b, 1.0)
