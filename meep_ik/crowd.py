"""Crowds of one rig as struct-of-arrays tables, solved a whole frame at a time.

A :class:`Crowd` holds ``m`` characters that share one :class:`~meep_ik.skeleton.Skeleton`
as tables a simulation fills and reads with numpy, no ECS needed:

* ``animated_positions`` (m, n, 3) / ``animated_rotations`` (m, n, 4) float32: the local
  pose animation wrote this frame (IK only reads it);
* ``root_positions`` (m, 3) / ``root_rotations`` (m, 4) float64: each character's
  model-to-world transform (rotations x y z w, unit within 1e-3, used normalised);
* ``pose_positions`` (m, n, 3) / ``pose_rotations`` (m, n, 4) float32: the output, the
  animated pose with the IK corrections, rewritten every frame (no drift);
* ``in_view`` (m,) bool: characters out of view are skipped, both poses untouched;
* per leg (L legs, default both feet) and solver, ``two_bone`` / ``one_bone``: ``offset``,
  ``distance_min``, ``distance_max``, ``strength``, ``limit`` (m, L) float64, and for 1BSA
  ``axis`` (m, L, 3) float32 with ``default_axis`` (m, L) bool.  They mean what the
  :class:`~meep_ik.ecs.IKConstraint` fields of the same names mean.

:meth:`Crowd.update` runs the frame of ``docs/crowd.md``: forward kinematics of the bones the
legs read, one contact per leg (two raycasts, shared by its 2BIK and 1BSA), two-bone IK to
the contact, each bone's change clamped to its limit, the foot aligned to the contact
normal, the output pose written.  On a height grid it is one njit call (``parallel=True``:
chunks of 256 characters on numba's threads, the same bits); on a mesh, the rays go
through Embree between three njit calls per chunk.  Scratch is allocated once and reused:
a steady frame allocates nothing on a height grid.
"""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import numba
import numpy as np

from . import _threads
from . import _validate as V
from ._kernels import adaptation as _A
from ._kernels import crowd as _K
from .adaptation import Adaptation
from .contact import _up_axis
from .skeleton import HumanoidBoneType, Skeleton
from .terrain import Terrain

__all__ = ["Crowd", "SolverTable", "OneBoneTable", "CrowdResults", "EMBREE_CHUNK"]

EMBREE_CHUNK = 8192        # characters per Embree raycast call on mesh ground

_DEFAULTS = dict(offset=0.0, distance_min=0.0, distance_max=0.1, strength=1.0,
                 limit=0.9 * math.pi)
_SOLVER_NAME = ("2BIK", "1BSA")


class CrowdResults(NamedTuple):
    """Per character and leg, from the last :meth:`Crowd.update` (rows of characters out of
    view keep their older values).  ``point`` (m, L, 3) float64: the contact point (surface
    + the 2BIK offset along the normal; the 1BSA offset for a 1BSA-only leg), ``normal``
    (m, L, 3) float64, ``hit`` (m, L) bool: a ground contact; ``two_bone_weight`` /
    ``one_bone_weight`` (m, L) float32: strength x influence (``two_bone_influence`` /
    ``one_bone_influence`` (m, L) float64: the contact window's influence alone); ``two_bone_status`` (m, L)
    uint8: :mod:`meep_ik.two_bone` status bits of the unclamped solve; ``two_bone_written`` /
    ``one_bone_written`` (m, L) bool: rotations written; ``two_bone_clamped`` (m, L) bool:
    a written leg whose hip or knee change was cut to ``limit``.  With terrain adaptation
    (``Crowd(adaptation=...)``), ``point`` is the target ankle position, and ``hip_drop``
    (m,) float64 is how far the pelvis went down (metres along -up), ``planted`` (m, L) bool
    which feet are planted, ``lock_weight`` (m, L) float64 how far each lock is blended in
    (zeros without adaptation)."""
    point: np.ndarray
    normal: np.ndarray
    hit: np.ndarray
    two_bone_influence: np.ndarray
    two_bone_weight: np.ndarray
    two_bone_status: np.ndarray
    two_bone_written: np.ndarray
    two_bone_clamped: np.ndarray
    one_bone_influence: np.ndarray
    one_bone_weight: np.ndarray
    one_bone_written: np.ndarray
    hip_drop: np.ndarray
    planted: np.ndarray
    lock_weight: np.ndarray


class SolverTable:
    """One solver's per-leg parameters: (m, L) float64 arrays ``offset`` (metres along the
    normal, above the surface), ``distance_min`` / ``distance_max`` (the hover window as a
    fraction of the limb length: full influence at or below min, none from max),
    ``strength`` in [0, 1] and ``limit`` (radians >= 0, pi or more: none).  Assigning an
    attribute writes into the table (broadcast), so a number sets every character."""

    _FIELDS = ("offset", "distance_min", "distance_max", "strength", "limit")

    def __init__(self, crowd, arrays):
        object.__setattr__(self, "_crowd", crowd)
        object.__setattr__(self, "_arrays", arrays)

    def __getattr__(self, name):
        arrays = object.__getattribute__(self, "_arrays")
        if name in arrays:
            return arrays[name][:self._crowd._count]
        raise AttributeError(name)

    def __setattr__(self, name, value):
        if name not in self._arrays:
            raise AttributeError(f"{type(self).__name__} has no table {name!r}; tables are "
                                 f"{', '.join(self._arrays)}")
        self._arrays[name][:self._crowd._count] = value

    def __dir__(self):
        return list(self._arrays)


class OneBoneTable(SolverTable):
    """:class:`SolverTable` of 1BSA, plus ``axis`` (m, L, 3) float32, the foot-local axis
    turned onto the ground normal (any length but zero), used where ``default_axis``
    (m, L) bool is False; where it is True (the default), the foot's bone-local direction
    that points world-up in the rest pose as the root rotation places it."""


def _bone(skeleton, leg):
    if isinstance(leg, (int, np.integer)) and not isinstance(leg, bool):
        b = int(leg)
        if not 0 <= b < len(skeleton):
            raise ValueError(f"legs: bone index {b} is not a bone of the {len(skeleton)}-bone "
                             "skeleton")
        return b
    t = HumanoidBoneType.parse(leg, "legs")
    b = skeleton.bone_by_type(t)
    if b is None:
        raise ValueError(f"legs: the skeleton has no bone tagged {t.value!r}; tag one with a "
                         "BoneMapping (Skeleton(..., mapping=...)) or pass its bone index")
    return b


def _flags(name, v, L):
    if isinstance(v, (bool, np.bool_)):
        return np.full(L, bool(v))
    try:
        f = list(v)
    except TypeError:
        raise TypeError(f"{name}: expected a bool or one bool per leg, got {v!r}") from None
    if len(f) != L or not all(isinstance(x, (bool, np.bool_)) for x in f):
        raise ValueError(f"{name}: expected {L} bools (one per leg), got {v!r}")
    return np.array(f, np.bool_)


class Crowd:
    """Characters sharing one rig, in tables, with foot IK on a terrain (see the module doc).

    ``skeleton``: the rig.  ``count``: characters to start with (rest pose, identity root,
    in view, default parameters; :meth:`add` / :meth:`remove` change it).  ``legs``: the
    effector of each leg, a :class:`~meep_ik.skeleton.HumanoidBoneType` (or its string) or
    a bone index; its parent and grandparent are the shin and thigh.  ``two_bone`` /
    ``one_bone``: whether each leg gets 2BIK / 1BSA (a bool, or one per leg).  ``terrain``:
    a :class:`~meep_ik.terrain.Terrain` or None (then the output pose is the animated
    pose).  ``up``: the world up axis.  ``eps`` / ``soften``: the two-bone solver's.
    ``parallel``: spread a frame on a height grid over numba's threads (the same bits).

    The tables are properties returning views of the first ``count`` rows: read or write
    them in place (``crowd.animated_rotations[:] = clip[frame]``), or assign (the values
    are copied in).  Views taken before :meth:`add` / :meth:`remove` may point at old
    storage: take them again after.
    """

    def __init__(self, skeleton: Skeleton, count: int = 0, *,
                 legs=("foot-left", "foot-right"), two_bone=True, one_bone=True,
                 terrain: Terrain | None = None, up=(0.0, 1.0, 0.0), eps: float = 1e-3,
                 soften: float = 0.0, parallel: bool = False,
                 adaptation: Adaptation | None = Adaptation()) -> None:
        if not isinstance(skeleton, Skeleton):
            raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got "
                            f"{type(skeleton).__name__}")
        self._skeleton = skeleton
        if isinstance(legs, (str, HumanoidBoneType, int, np.integer)):
            legs = (legs,)
        feet = [_bone(skeleton, leg) for leg in legs]
        if not feet:
            raise ValueError("legs: expected at least one leg")
        L = len(feet)
        has2 = _flags("two_bone", two_bone, L)
        has1 = _flags("one_bone", one_bone, L)
        chains = []
        for leg, foot in zip(legs, feet):
            try:
                chains.append(skeleton.chain(foot, 3))
            except ValueError as e:
                raise ValueError(f"legs: {leg!r}: {e}") from None
        _check_independent(skeleton, chains, has2, has1, legs)
        self._legs = tuple(legs)
        # the bones forward kinematics visits: the chains and their ancestors, in index
        # order (each parent before its child)
        need = set()
        for ch in chains:
            b = ch[0]
            while b >= 0:
                need.add(b)
                b = int(skeleton.parents[b])
            need.update(ch)
        fk_bones = np.array(sorted(need), np.int64)
        where = {b: j for j, b in enumerate(fk_bones.tolist())}
        fk_parent = np.array([where.get(int(skeleton.parents[b]), -1) for b in fk_bones],
                             np.int64)
        legs_arr = np.array(chains, np.int64).reshape(L, 3)
        fk_legs = np.vectorize(where.__getitem__, otypes=[np.int64])(legs_arr).reshape(L, 3)
        self._up = _up_axis(up, terrain)
        rest_axis = np.ascontiguousarray(skeleton.rest_local_axes(self._up)[legs_arr[:, 2]])
        rest_foot = np.ascontiguousarray(skeleton.rest_world()[1][legs_arr[:, 2]])
        toes = np.array([_toe(skeleton, f) for f in legs_arr[:, 2]], np.int64)
        pelvis = _pelvis(skeleton, legs_arr[:, 0], where)
        on_legs = set()
        for ch in chains:
            b = ch[0]
            while b >= 0:
                on_legs.add(b)
                b = int(skeleton.parents[b])
        lean = np.array([b for b in range(len(skeleton)) if pelvis >= 0
                         and int(skeleton.parents[b]) == fk_bones[pelvis] and b not in on_legs],
                        np.int64)
        self._rig = _K.Rig(fk_bones, fk_parent, legs_arr, fk_legs, has2, has1, rest_axis,
                           rest_foot, toes, lean)
        self.terrain = terrain
        self.eps = V.real("eps", eps, minimum=0.0)
        self.soften = V.real("soften", soften, minimum=0.0, maximum=1.0)
        if adaptation is not None and not isinstance(adaptation, Adaptation):
            raise TypeError(f"adaptation: expected a meep_ik.Adaptation or None, got "
                            f"{type(adaptation).__name__}")
        if adaptation is not None and self.soften != 0.0:
            raise ValueError("soften: the adapted frame damps the knee by "
                             "Adaptation(knee_soften=...); pass soften=0 (or adaptation=None)")
        self._adaptation = adaptation
        self._pelvis = pelvis
        if adaptation is not None and adaptation.hips and self._pelvis < 0:
            raise ValueError("adaptation: hips=True needs a bone above every thigh (the pelvis) "
                             "to lower; these legs have none: pass Adaptation(hips=False)")
        self.parallel = parallel
        self._count = 0
        self._cap = 0
        self._t = {}
        if isinstance(count, bool) or not isinstance(count, numbers.Integral):
            raise TypeError(f"count: expected an int >= 0, got {type(count).__name__}")
        if count < 0:
            raise ValueError(f"count: expected an int >= 0, got {count}")
        self._grow(max(int(count), 1))
        self._sc = {}
        if count:
            self.add(count)

    # ------------------------------------------------------------------ storage
    _TABLES = (  # name, shape after (m,), dtype, default row
        ("animated_positions", "n3", np.float32, None),
        ("animated_rotations", "n4", np.float32, None),
        ("pose_positions", "n3", np.float32, None),
        ("pose_rotations", "n4", np.float32, None),
        ("root_positions", (3,), np.float64, 0.0),
        ("root_rotations", (4,), np.float64, (0.0, 0.0, 0.0, 1.0)),
        ("in_view", (), np.bool_, True),
    )

    def _grow(self, cap):
        n, L = len(self._skeleton), len(self._legs)
        t = {}
        shapes = {"n3": (n, 3), "n4": (n, 4)}
        for name, shape, dt, _ in self._TABLES:
            t[name] = np.zeros((cap,) + shapes.get(shape, shape), dt)
        for s in ("2", "1"):
            for f in SolverTable._FIELDS:
                t[f + s] = np.zeros((cap, L), np.float64)
        t["axis"] = np.zeros((cap, L, 3), np.float32)
        t["default_axis"] = np.zeros((cap, L), np.bool_)
        z = np.zeros
        t["res"] = _K.Results(z((cap, L, 3)), z((cap, L, 3)), z((cap, L), np.bool_),
                              z((cap, L)), z((cap, L), np.float32), z((cap, L), np.uint8),
                              z((cap, L), np.bool_), z((cap, L), np.bool_), z((cap, L)),
                              z((cap, L), np.float32), z((cap, L), np.bool_))
        t["state"] = _A.State(z(cap, np.bool_), z(cap), z(cap), z((cap, L, 3)), z((cap, L)),
                              z((cap, L), np.bool_), z((cap, L, 3)), z((cap, L)),
                              z((cap, L, 4)), z((cap, L), np.bool_), z((cap, 4)))
        t["active"] = np.zeros(cap, np.int64)
        c = self._count
        for k, a in self._t.items():
            if isinstance(a, tuple):
                for new, old in zip(t[k], a):
                    new[:c] = old[:c]
            else:
                t[k][:c] = a[:c]
        self._t = t
        self._cap = cap
        self.two_bone = SolverTable(self, {f: t[f + "2"] for f in SolverTable._FIELDS})
        self.one_bone = OneBoneTable(self, {**{f: t[f + "1"] for f in SolverTable._FIELDS},
                                            "axis": t["axis"],
                                            "default_axis": t["default_axis"]})
        self._p2 = _K.Params(*(t[f + "2"] for f in SolverTable._FIELDS))
        self._p1 = _K.Params(*(t[f + "1"] for f in SolverTable._FIELDS))

    def add(self, n: int = 1) -> np.ndarray:
        """Append ``n`` characters (rest pose, identity root at the origin, in view, default
        parameters: offset 0, distance (0, 0.1), strength 1, limit 0.9 pi, default axis);
        returns their indices."""
        if isinstance(n, bool) or not isinstance(n, numbers.Integral):
            raise TypeError(f"n: expected an int >= 0, got {type(n).__name__}")
        if n < 0:
            raise ValueError(f"n: expected an int >= 0, got {n}")
        n = int(n)
        c = self._count
        if c + n > self._cap:
            self._grow(max(c + n, 2 * self._cap))
        t, sk = self._t, self._skeleton
        rows = slice(c, c + n)
        for name in ("animated_positions", "pose_positions"):
            t[name][rows] = sk.rest_positions
        for name in ("animated_rotations", "pose_rotations"):
            t[name][rows] = sk.rest_rotations
        for name, _, _, default in self._TABLES[4:]:
            t[name][rows] = default
        for s in ("2", "1"):
            for f, v in _DEFAULTS.items():
                t[f + s][rows] = v
        t["axis"][rows] = self._rig.rest_axis
        t["default_axis"][rows] = True
        for a in t["res"] + t["state"]:
            a[rows] = 0
        t["state"].tilt[rows, :, 3] = 1.0
        t["state"].lean[rows, 3] = 1.0
        self._count = c + n
        return np.arange(c, c + n)

    def remove(self, indices) -> None:
        """Remove the characters at ``indices`` (ints or a bool mask); the others keep their
        order (indices after a removed one move down)."""
        keep = np.ones(self._count, np.bool_)
        try:
            keep[indices] = False
        except (IndexError, TypeError, ValueError):
            raise ValueError(f"indices: expected character indices in [0, {self._count}) or a "
                             f"bool mask of {self._count}, got {indices!r}") from None
        c = int(keep.sum())
        for k, a in self._t.items():
            if k == "active":
                continue
            for arr in (a if isinstance(a, tuple) else (a,)):
                arr[:c] = arr[:self._count][keep]
        self._count = c

    def __len__(self):
        return self._count

    @property
    def skeleton(self):
        return self._skeleton

    @property
    def legs(self):
        """The legs as given, in table column order."""
        return self._legs

    @property
    def leg_bones(self):
        """(L, 3) int: each leg's thigh, shin and foot bone indices."""
        return self._rig.legs.copy()

    @property
    def up(self):
        return self._up

    @property
    def terrain(self):
        return self._terrain

    @terrain.setter
    def terrain(self, t):
        if t is not None and not isinstance(t, Terrain):
            raise TypeError(f"terrain: expected a meep_ik.Terrain or None, got {type(t).__name__}")
        if t is not None:
            _up_axis(self._up, t)          # (a height grid needs an up with a +y component)
        self._terrain = t

    @property
    def parallel(self):
        return self._parallel

    @parallel.setter
    def parallel(self, v):
        self._parallel = V.flag("parallel", v)

    @property
    def results(self) -> CrowdResults:
        """:class:`CrowdResults` of the last frame, views of the first ``count`` rows."""
        c = self._count
        st = self._t["state"]
        return CrowdResults(*(a[:c] for a in self._t["res"]),
                            *(a[:c] for a in (st.drop, st.planted, st.lockw)))

    @property
    def adaptation(self):
        """The :class:`~meep_ik.adaptation.Adaptation` options, or None (Meep's frame)."""
        return self._adaptation

    @property
    def plant_channels(self):
        """(m, L) bool: the caller's foot plants, read each frame by
        ``Adaptation(lock="channels")`` (True: planted)."""
        return self._t["state"].channel[:self._count]

    @plant_channels.setter
    def plant_channels(self, value):
        self._t["state"].channel[:self._count] = value

    def reset_adaptation(self, indices=None):
        """Forget the adaptation state (hip drop, plants, locks, foot tilt) of the characters
        at ``indices`` (all by default): their next frame starts afresh, as after a cut."""
        valid = self._t["state"].valid[:self._count]
        if indices is None:
            valid[:] = False
        else:
            valid[indices] = False

    def table_bytes(self):
        """Bytes of table memory per character (poses, roots, parameters, results; not the
        per-frame scratch, which is per chunk)."""
        per = 0
        for k, a in self._t.items():
            for arr in (a if isinstance(a, tuple) else (a,)):
                per += arr.nbytes
        return per / self._cap

    # ------------------------------------------------------------------ frame
    def _scratch(self, workers, rows):
        key = (workers, rows)
        sc = self._sc.get(key)
        if sc is None:
            K = self._rig.fk_bones.shape[0]
            S = rows * len(self._legs)
            f8, f4 = np.float64, np.float32
            spec = dict(fkp=((rows, K, 3), f8), fkr=((rows, K, 4), f8), climb=((S,), f8),
                        reach=((S,), f8), cs=((S, 3), f8), cn=((S, 3), f8), inf1=((S,), f8),
                        tb_w=((S,), f4), tb_st=((S,), np.uint8), ob_w=((S,), f4),
                        ob_limit=((S,), f4), ad_h=((S,), f8), ad_x=((S, 3), f8),
                        ad_new=((rows,), np.bool_))
            for r in ("r1", "r2"):
                spec.update({r + "o": ((S, 3), f8), r + "d": ((S, 3), f8), r + "m": ((S,), f8),
                             r + "hit": ((S,), np.bool_), r + "pt": ((S, 3), f8),
                             r + "n": ((S, 3), f8), r + "t": ((S,), f8)})
            for f in ("tb_a", "tb_b", "tb_c", "tb_t", "ob_axis", "ob_normal"):
                spec[f] = ((S, 3), f4)
            for f in ("tb_agr", "tb_bgr", "tb_alr", "tb_blr", "tb_alr0", "tb_blr0", "ob_rot",
                      "ob_par", "ob_out"):
                spec[f] = ((S, 4), f4)
            sc = _K.Scratch(**{k: np.zeros((workers,) + s, d) for k, (s, d) in spec.items()})
            self._sc = {key: sc}           # one layout kept: the one in use
        return sc

    def update(self, dt: float | None = None) -> None:
        """Solve one frame for every character in view.  ``dt``: seconds since the last
        frame (finite, >= 0 with adaptation), or None; Meep's frame is stateless, the
        adapted one reads ``dt`` for its smoothing, plant speeds and rates (None or 0: a
        cut, every character's adaptation state starts again).  Raises TypeError /
        ValueError naming the character and what to fix before anything is written;
        returns None."""
        ad = self._adaptation
        if dt is not None:
            dt = V.real("dt", dt, minimum=0.0 if ad is not None else None)
        t, rig, c = self._t, self._rig, self._count
        na, code, i, where, solver = _K.check_frame(
            t["in_view"], c, t["animated_positions"], t["animated_rotations"],
            t["root_positions"], t["root_rotations"], rig, self._p2, self._p1, t["axis"],
            t["default_axis"], t["active"])
        if code != _K.OK:
            raise ValueError(self._message(code, i, where, solver))
        st = t["state"]
        if ad is not None:
            code, i, where, solver = _A.unused_settings(
                t["in_view"], c, rig, self._p2, self._p1, _DEFAULTS["distance_min"],
                _DEFAULTS["distance_max"])
            if code:
                raise ValueError(self._unused_message(code, i, where, solver))
            _A.begin(t["in_view"], c, st.valid, 0.0 if dt is None else dt)
        if na == 0:
            return
        lp, lr = t["animated_positions"], t["animated_rotations"]
        pp, pr = t["pose_positions"], t["pose_rotations"]
        active = t["active"]
        if self._terrain is None:
            idx = active[:na]
            pp[idx] = lp[idx]
            pr[idx] = lr[idx]
            st.valid[idx] = False
            return
        up = np.array(self._up)
        eps, soften = np.float32(self.eps), np.float32(self.soften)
        rp, rr = t["root_positions"], t["root_rotations"]
        if ad is None:
            args = (rig, self._p2, self._p1, t["axis"], t["default_axis"], up, eps, soften)
            kernels = (_K.frame_serial, _K.frame_parallel)
        else:
            op = ad._opts(self._pelvis, 0.0 if dt is None else dt)
            args = (rig, self._p2, self._p1, t["axis"], t["default_axis"], st, op, up, eps)
            kernels = (_A.frame_serial, _A.frame_parallel)
        ter = self._terrain
        if ter.backend == "heightfield":
            par = _threads.parallel(self._parallel)
            sc = self._scratch(numba.get_num_threads() if par else 1, _K.CHUNK)
            kernels[par](na, ter._heights, ter._grid, active, lp, lr, rp, rr, *args, sc, pp, pr,
                         t["res"])
            return
        self._frame_embree(na, ter, active, lp, lr, t, args, pp, pr)

    def _frame_embree(self, na, ter, active, lp, lr, t, args, pp, pr):
        """A frame on mesh ground: the stages from here, chunk by chunk, the rays by Embree."""
        rows = min(EMBREE_CHUNK, max(na, 1))
        sc = self._scratch(1, rows)
        L = len(self._legs)
        rp, rr, res = t["root_positions"], t["root_rotations"], t["res"]

        def cast(r, n):
            o, d, m, hit, pt, nr, dist = (getattr(sc, r + k)[0][:n]
                                          for k in ("o", "d", "m", "hit", "pt", "n", "t"))
            ter.raycast(o, d, m, out=(hit, pt, nr, dist))

        for k0 in range(0, na, rows):
            k1 = min(na, k0 + rows)
            n = (k1 - k0) * L
            _K.stage_fk(k0, k1, 0, active, lp, lr, rp, rr, args[0], sc)
            if self._adaptation is None:
                rig, p2, p1, axis, default_axis, up, eps, soften = args
                _K.stage_a(k0, k1, 0, active, rig, p2, p1, up, sc)
                cast("r1", n)
                _K.stage_b(k0, k1, 0, rig, up, sc)
                cast("r2", n)
                _K.stage_c(k0, k1, 0, active, lr, rig, p1, p2, up, eps, soften, sc, res)
                _K.stage_d(k0, k1, 0, active, lp, lr, rr, rig, p1, p2, axis, default_axis, up,
                           sc, res)
                _K.stage_e(k0, k1, 0, active, lp, lr, rig, sc, pp, pr, res)
            else:
                rig, p2, p1, axis, default_axis, st, op, up, eps = args
                _A.stage_a(k0, k1, 0, active, lp, rp, rig, st, op, up, sc)
                cast("r1", n)
                if op.toes:
                    cast("r2", n)
                _A.stage_c(k0, k1, 0, active, lr, rig, p2, p1, st, op, up, eps, sc, res)
                _A.stage_d(k0, k1, 0, active, lp, lr, rr, rig, p2, p1, st, op, axis,
                           default_axis, up, sc, res)
                _A.stage_e(k0, k1, 0, active, lp, lr, rr, rig, st, op, up, sc, pp, pr, res)

    def _unused_message(self, code, i, where, solver):
        table = ("two_bone", "one_bone")[solver]
        leg = f"leg {where} ({self._legs[where]!r}), {table} ({_SOLVER_NAME[solver]})"
        if code == _A.UNUSED_WINDOW:
            return (f"character {i}, {leg}: distance_min / distance_max are not read by the "
                    "terrain-adapted frame (it places every foot over the ground, no hover "
                    f"window): leave them at ({_DEFAULTS['distance_min']}, "
                    f"{_DEFAULTS['distance_max']}), or use Crowd(adaptation=None)")
        return (f"character {i}, {leg}: offset differs from the leg's two_bone.offset; the "
                "adapted frame places the foot by its leg's (the sole's lift): set both to the "
                "same value, or use Crowd(adaptation=None)")

    def _message(self, code, i, where, solver):
        sk = self._skeleton
        if code == _K.POSE:
            return (f"character {i}: animated pose: bone {where} ({sk.names[where]!r}) contains "
                    "NaN or inf; pass finite values (IK wrote nothing this frame)")
        if code == _K.ROOT_POSITION:
            return f"character {i}: root_positions contains NaN or inf; pass finite values"
        if code == _K.ROOT_ROTATION:
            n = float(np.linalg.norm(self._t["root_rotations"][i]))
            return (f"character {i}: root_rotations: expected a unit quaternion (x, y, z, w), "
                    f"got length {n:.6g}; normalise it")
        table = ("two_bone", "one_bone")[solver]
        leg = f"leg {where} ({self._legs[where]!r}), {table} ({_SOLVER_NAME[solver]})"
        fix = {_K.OFFSET: "offset: contains NaN or inf; pass finite metres",
               _K.DISTANCE: "distance_min / distance_max: expected 0 <= min <= max < inf",
               _K.STRENGTH: "strength: expected a value in [0, 1]",
               _K.LIMIT: "limit: expected finite radians >= 0 (pi or more: no limit)",
               _K.AXIS: "axis: expected a finite non-zero direction (or default_axis True)"}
        return f"character {i}, {leg}: {fix[code]}"


def _toe(skeleton, foot):
    """The foot's toe: its child tagged as a toe, else its only child; -1 when it has none
    (or several, none tagged)."""
    kids = [b for b in range(len(skeleton)) if int(skeleton.parents[b]) == foot]
    toes = {skeleton.bone_by_type("toe-left"), skeleton.bone_by_type("toe-right")}
    tagged = [b for b in kids if b in toes]
    if tagged:
        return tagged[0]
    return kids[0] if len(kids) == 1 else -1


def _pelvis(skeleton, thighs, where):
    """The place in the FK bone list of the deepest bone above every thigh (the one the hip
    drop moves), or -1 when the thighs share no ancestor."""
    parents = skeleton.parents
    common = None
    for a in thighs:
        chain, b = [], int(parents[a])
        while b >= 0:
            chain.append(b)
            b = int(parents[b])
        common = chain if common is None else [b for b in common if b in set(chain)]
    return where[common[0]] if common else -1


def _check_independent(skeleton, chains, has2, has1, legs):
    """No leg may write a bone that another leg reads through its ancestors or writes: one
    frame solves every leg at once."""
    parents = skeleton.parents
    def above(b):
        out = set()
        while b >= 0:
            out.add(b)
            b = int(parents[b])
        return out
    written = [(set(ch[:2]) if h2 else set()) | ({ch[2]} if h1 else set())
               for ch, h2, h1 in zip(chains, has2, has1)]
    reads = [above(ch[2]) for ch in chains]
    for x in range(len(chains)):
        for y in range(len(chains)):
            if x != y and written[x] & reads[y]:
                raise ValueError(f"legs: {legs[x]!r} and {legs[y]!r}: the first writes a bone "
                                 "the second reads; give each leg its own chain")


def _table_property(name, doc):
    def get(self):
        return self._t[name][:self._count]

    def set_(self, value):
        self._t[name][:self._count] = value
    return property(get, set_, doc=doc)


for _name, _doc in (
        ("animated_positions", "(m, n, 3) float32 animated local positions (IK reads them)."),
        ("animated_rotations", "(m, n, 4) float32 animated local rotations, x y z w."),
        ("pose_positions", "(m, n, 3) float32 output local positions (the animated ones)."),
        ("pose_rotations", "(m, n, 4) float32 output local rotations: animated + IK."),
        ("root_positions", "(m, 3) float64 model-to-world translation per character."),
        ("root_rotations", "(m, 4) float64 model-to-world rotation per character (unit)."),
        ("in_view", "(m,) bool: characters out of view are skipped, poses untouched.")):
    setattr(Crowd, _name, _table_property(_name, _doc))
