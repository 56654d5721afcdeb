"""Crowds larger than one process: resident shards on Ray (``pip install 'meep_ik[ray]'``).

A :class:`DistributedCrowd` reads like a :class:`~meep_ik.crowd.Crowd`: numpy tables on the
driver (``animated_positions`` ..., ``root_positions``, ``in_view``, ``pose_positions`` /
``pose_rotations``), ``update(dt)``, ``add`` / ``remove``.  Its characters live in shards,
contiguous row ranges each held by a Ray actor that owns a ``Crowd`` of them, the
``Terrain`` (sent once through Ray's object store; an Embree scene is rebuilt on the
worker) and its loaded kernels.  Per frame a shard receives only what the caller drives:

* the animated poses of its rows, or, with a ``clip`` (local poses (K, n, ·) held by every
  worker), just each character's clip frame (``clip_frames``: 8 bytes a character);
* the root transforms and in-view flags;

and sends back only what ``fetch`` asks for: the output poses of the characters in view
(the default), of all, or nothing.  Parameters go out when :meth:`set_param` changes them.

Faults: a shard whose actor died is replaced and rebuilt from the rows the driver holds,
and the frame is solved again for it; the crowd keeps every character.  Its characters'
adaptation state (hips, locks, foot tilt) starts again there (as after
``Crowd.reset_adaptation``).  A frame that still cannot complete raises ``RuntimeError``
and writes no output.  ``add`` / ``remove`` re-shard the crowd (every adaptation state
starts again).  Ray starts on this machine only (the loopback address) unless ``address``
names a cluster.
"""
from __future__ import annotations

import re

import numpy as np

from .crowd import Crowd, SolverTable
from .skeleton import Skeleton

__all__ = ["DistributedCrowd"]

_INPUTS = ("animated_positions", "animated_rotations", "root_positions", "root_rotations",
           "in_view")
_CHAR = re.compile(r"character (\d+)")


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError("meep_ik.distributed needs Ray: pip install 'meep_ik[ray]' (or "
                          "pip install ray)") from None
    return ray


def _shard_class(ray):
    @ray.remote
    class Shard:
        """One shard: a Crowd of a row range, its terrain and (optionally) the clip."""

        def __init__(self, skeleton, terrain, options, clip):
            self.crowd = Crowd(skeleton, 0, terrain=terrain, **options)
            self.clip = clip
            self.offset = 0

        def load(self, offset, rows, params):
            """Hold ``rows`` (a dict of the input tables' row slices) as characters
            ``offset ..``; their state starts afresh."""
            c = self.crowd
            c.remove(np.arange(len(c)))
            n = len(rows["in_view"])
            c.add(n)
            self.offset = offset
            for k, v in rows.items():
                if k == "clip_frames":
                    self._clip(v)
                else:
                    getattr(c, k)[:] = v
            self.params(params)
            if n:
                # load (or compile) the kernels now, not in the first frame; then start
                # the adaptation state afresh, as on any first frame
                c.update(None)
                c.reset_adaptation()
            return n

        def params(self, params):
            for (solver, name), v in params.items():
                getattr(getattr(self.crowd, solver), name)[:] = v
            return True

        def _clip(self, frames):
            lp, lr = self.clip
            self.crowd.animated_positions[:] = lp[frames]
            self.crowd.animated_rotations[:] = lr[frames]

        def step(self, dt, inputs, fetch):
            c = self.crowd
            for k, v in inputs.items():
                if k == "clip_frames":
                    self._clip(v)
                else:
                    getattr(c, k)[:] = v
            try:
                c.update(dt)
            except (TypeError, ValueError) as e:
                # name the character by its index in the whole crowd
                msg = _CHAR.sub(lambda m: f"character {int(m.group(1)) + self.offset}", str(e))
                raise type(e)(msg) from None
            if fetch is None:
                return None
            if isinstance(fetch, np.ndarray):
                rows = np.flatnonzero(fetch)
            else:
                rows = np.flatnonzero(c.in_view) if fetch == "in_view" else np.arange(len(c))
            return rows, c.pose_positions[rows], c.pose_rotations[rows]

        def ping(self):
            return len(self.crowd)

    return Shard


class DistributedCrowd:
    """Characters of one rig in ``shards`` Ray actors, stepped like one
    :class:`~meep_ik.crowd.Crowd` (see the module doc).

    ``skeleton``, ``count``, ``terrain`` and ``crowd_options`` (``legs``, ``two_bone``,
    ``one_bone``, ``up``, ``eps``, ``soften``, ``parallel``, ``adaptation``) mean what they
    mean for ``Crowd``.  ``clip``: ``(local_positions (K, n, 3), local_rotations (K, n, 4))``
    held by every worker: the caller then sets ``clip_frames`` (m,) instead of the animated
    poses.  ``fetch``: ``"in_view"`` (default), ``"all"``, None or an (m,) bool mask: which
    output poses come back each frame (the others keep their last values on the driver).  ``address``: a Ray
    cluster's address (None: this machine, started on the loopback address unless Ray is
    running already); ``ray_init``: more ``ray.init`` keywords.  Close it with
    :meth:`close` (or use it as a context manager): its actors go, and a Ray it started
    shuts down.
    """

    def __init__(self, skeleton, count=0, *, shards=2, terrain=None, clip=None, fetch="in_view",
                 address=None, ray_init=None, **crowd_options):
        ray = _ray()
        if not isinstance(skeleton, Skeleton):
            raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got "
                            f"{type(skeleton).__name__}")
        if isinstance(shards, bool) or not isinstance(shards, (int, np.integer)) or shards < 1:
            raise ValueError(f"shards: expected an int >= 1, got {shards!r}")
        self.fetch = fetch
        self._fetch_now = None if fetch is None or not isinstance(fetch, str) else fetch
        # a local crowd of one character checks the options and holds the table layout
        self._local = Crowd(skeleton, 1, terrain=terrain, **crowd_options)
        self._skeleton, self._options, self._terrain = skeleton, crowd_options, terrain
        n = len(skeleton)
        if clip is not None:
            lp, lr = (np.ascontiguousarray(a, np.float32) for a in clip)
            if lp.ndim != 3 or lp.shape[1:] != (n, 3) or lr.shape != lp.shape[:1] + (n, 4):
                raise ValueError(f"clip: expected (K, {n}, 3) and (K, {n}, 4) local poses, got "
                                 f"{lp.shape} and {lr.shape}")
            clip = (lp, lr)
        self._clip = clip
        self._started = False
        if not ray.is_initialized():
            kw = dict(ray_init or {})
            if address is None:
                kw.setdefault("_node_ip_address", "127.0.0.1")
                kw.setdefault("include_dashboard", False)
                kw.setdefault("log_to_driver", False)
            ray.init(address=address, **kw)
            self._started = True
        self._ray = ray
        self._Shard = _shard_class(ray)
        self._refs = (ray.put(terrain), ray.put(clip))
        self._m = 0
        self._t = {}
        self._params = {}
        self._grow(max(int(count), 1))
        self._actors = [self._new_actor() for _ in range(shards)]
        self._bounds = None
        self.replaced = 0           # actors replaced after a fault, so far
        if count:
            self.add(count)
        else:
            self._reshard()

    # ------------------------------------------------------------------ tables
    def _grow(self, cap):
        old, t = self._t, {}
        loc = self._local._t
        for k in _INPUTS:
            t[k] = np.zeros((cap,) + loc[k].shape[1:], loc[k].dtype)
        for k in ("pose_positions", "pose_rotations"):
            t[k] = np.zeros((cap,) + loc[k].shape[1:], loc[k].dtype)
        t["clip_frames"] = np.zeros(cap, np.int64)
        L = len(self._local.legs)
        for solver in ("two_bone", "one_bone"):
            for f in SolverTable._FIELDS:
                t[(solver, f)] = np.zeros((cap, L), np.float64)
        for k, a in old.items():
            t[k][:self._m] = a[:self._m]
        self._t = t
        self._cap = cap

    def __len__(self):
        return self._m

    def add(self, n: int = 1) -> np.ndarray:
        """Append ``n`` characters (the defaults of ``Crowd.add``); re-shards the crowd.
        Returns their indices."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n: expected an int >= 0, got {n!r}")
        m = self._m
        if m + n > self._cap:
            self._grow(max(m + n, 2 * self._cap))
        loc = self._local
        for k in _INPUTS + ("pose_positions", "pose_rotations"):
            self._t[k][m:m + n] = loc._t[k][0]
        for solver in ("two_bone", "one_bone"):
            for f in SolverTable._FIELDS:
                self._t[(solver, f)][m:m + n] = getattr(getattr(loc, solver), f)[0]
        self._t["clip_frames"][m:m + n] = 0
        self._m = m + n
        self._reshard()
        return np.arange(m, m + n)

    def remove(self, indices):
        """Remove the characters at ``indices`` (ints or a bool mask), the others in order;
        re-shards the crowd."""
        keep = np.ones(self._m, np.bool_)
        try:
            keep[indices] = False
        except (IndexError, TypeError, ValueError):
            raise ValueError(f"indices: expected character indices in [0, {self._m}) or a bool "
                             f"mask of {self._m}, got {indices!r}") from None
        c = int(keep.sum())
        for a in self._t.values():
            a[:c] = a[:self._m][keep]
        self._m = c
        self._reshard()

    def set_param(self, solver, name, value, rows=slice(None)):
        """Set a parameter table (``solver`` ``"two_bone"`` / ``"one_bone"``, ``name`` one of
        ``offset``, ``distance_min``, ``distance_max``, ``strength``, ``limit``) for
        ``rows``; it goes to the shards with the next frame."""
        if solver not in ("two_bone", "one_bone") or name not in SolverTable._FIELDS:
            raise ValueError(f"solver / name: expected 'two_bone' or 'one_bone' and one of "
                             f"{', '.join(SolverTable._FIELDS)}, got {solver!r}, {name!r}")
        self._t[(solver, name)][:self._m][rows] = value
        self._params[(solver, name)] = True

    # ------------------------------------------------------------------ shards
    def _new_actor(self):
        return self._Shard.remote(self._skeleton, self._refs[0], self._options, self._refs[1])

    def _rows(self, a, b):
        rows = {k: self._t[k][a:b] for k in _INPUTS}
        if self._clip is not None:
            rows["clip_frames"] = self._t["clip_frames"][a:b]
        return rows

    def _all_params(self, a, b):
        return {(s, f): self._t[(s, f)][a:b] for s in ("two_bone", "one_bone")
                for f in SolverTable._FIELDS}

    def _reshard(self):
        """Even contiguous row ranges, one per actor; each loads its rows."""
        S = len(self._actors)
        self._bounds = np.linspace(0, self._m, S + 1).astype(np.int64)
        refs = [act.load.remote(int(a), self._rows(a, b), self._all_params(a, b))
                for act, a, b in zip(self._actors, self._bounds[:-1], self._bounds[1:])]
        self._get_all(refs, "load")
        self._params.clear()

    def rebalance(self, shards=None):
        """Spread the characters evenly again, over ``shards`` actors (default: as many as
        now); every adaptation state starts again."""
        if shards is not None:
            while len(self._actors) < shards:
                self._actors.append(self._new_actor())
            while len(self._actors) > max(1, shards):
                self._ray.kill(self._actors.pop())
        self._reshard()

    def _get_all(self, refs, what):
        ray = self._ray
        out = []
        for s, ref in enumerate(refs):
            try:
                out.append(ray.get(ref))
            except ray.exceptions.RayActorError:
                out.append(self._replace(s, what))
        return out

    def _replace(self, s, what, dt=None):
        """Actor ``s`` died: a new one, loaded from the driver's rows (and the frame solved
        again, for a step)."""
        ray = self._ray
        a, b = int(self._bounds[s]), int(self._bounds[s + 1])
        for _ in range(2):
            act = self._new_actor()
            self._actors[s] = act
            self.replaced += 1
            try:
                ray.get(act.load.remote(a, self._rows(a, b), self._all_params(a, b)))
                if what == "step":
                    return ray.get(act.step.remote(dt, self._inputs(a, b),
                                                   self._shard_fetch(a, b)))
                return b - a
            except ray.exceptions.RayActorError:
                continue
        raise RuntimeError(f"shard {s} (characters {a} .. {b - 1}): its actor died twice; the "
                           "frame was not completed and no output was written")

    def _shard_fetch(self, a, b):
        f = self._fetch_now
        return f[a:b] if isinstance(f, np.ndarray) else f

    def _inputs(self, a, b):
        rows = {k: self._t[k][a:b] for k in ("root_positions", "root_rotations", "in_view")}
        if self._clip is not None:
            rows["clip_frames"] = self._t["clip_frames"][a:b]
        else:
            rows["animated_positions"] = self._t["animated_positions"][a:b]
            rows["animated_rotations"] = self._t["animated_rotations"][a:b]
        return rows

    # ------------------------------------------------------------------ frame
    def update(self, dt: float | None = None) -> None:
        """One frame on every shard at once (see ``Crowd.update``).  The fetched output poses
        land in ``pose_positions`` / ``pose_rotations`` once every shard has answered;
        errors name the character by its index in the whole crowd, before anything is
        written."""
        ray = self._ray
        if self._clip is not None:
            k = self._t["clip_frames"][:self._m]
            K = len(self._clip[0])
            if k.size and (k.min() < 0 or k.max() >= K):
                bad = int(np.flatnonzero((k < 0) | (k >= K))[0])
                raise ValueError(f"character {bad}: clip_frames: {int(k[bad])} is not a frame of "
                                 f"the {K}-frame clip")
        if self._params:
            refs = []
            for act, a, b in zip(self._actors, self._bounds[:-1], self._bounds[1:]):
                refs.append(act.params.remote({key: self._t[key][a:b] for key in self._params}))
            self._get_all(refs, "params")
            self._params.clear()
        fetch = self.fetch
        if not (fetch is None or isinstance(fetch, str)):
            fetch = np.asarray(fetch, np.bool_)
            if fetch.shape != (self._m,):
                raise ValueError(f"fetch: expected 'in_view', 'all', None or a ({self._m},) bool "
                                 f"mask, got shape {fetch.shape}")
        elif fetch not in (None, "in_view", "all"):
            raise ValueError(f"fetch: expected 'in_view', 'all', None or a bool mask, got "
                             f"{fetch!r}")
        self._fetch_now = fetch
        refs = [act.step.remote(dt, self._inputs(a, b), self._shard_fetch(a, b))
                for act, a, b in zip(self._actors, self._bounds[:-1], self._bounds[1:])]
        results = []
        for s, ref in enumerate(refs):
            try:
                results.append(ray.get(ref))
            except ray.exceptions.RayActorError:
                results.append(self._replace(s, "step", dt))
            except ray.exceptions.RayTaskError as e:
                cause = getattr(e, "cause", None)
                if isinstance(cause, (TypeError, ValueError)):
                    raise type(cause)(str(cause)) from None
                raise
        if fetch is None:
            return
        pp, pr = self._t["pose_positions"], self._t["pose_rotations"]
        for a, r in zip(self._bounds[:-1], results):
            rows, p, q = r
            pp[a + rows] = p
            pr[a + rows] = q

    # ------------------------------------------------------------------ lifetime
    def close(self):
        """Kill the actors (and shut Ray down if this crowd started it)."""
        for act in getattr(self, "_actors", ()):
            try:
                self._ray.kill(act)
            except Exception:
                pass
        self._actors = []
        if getattr(self, "_started", False) and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def skeleton(self):
        return self._skeleton

    @property
    def shards(self):
        """The row ranges ``[(first, end), ...]`` of the shards."""
        return [(int(a), int(b)) for a, b in zip(self._bounds[:-1], self._bounds[1:])]


def _table(name, doc):
    def get(self):
        return self._t[name][:self._m]

    def set_(self, value):
        self._t[name][:self._m] = value
    return property(get, set_, doc=doc)


for _name, _doc in (
        ("animated_positions", "(m, n, 3) float32 animated local positions (without a clip)."),
        ("animated_rotations", "(m, n, 4) float32 animated local rotations (without a clip)."),
        ("root_positions", "(m, 3) float64 model-to-world translations."),
        ("root_rotations", "(m, 4) float64 model-to-world rotations."),
        ("in_view", "(m,) bool: characters out of view are skipped."),
        ("clip_frames", "(m,) int: each character's frame of the clip (with a clip)."),
        ("pose_positions", "(m, n, 3) float32 output local positions (fetched rows)."),
        ("pose_rotations", "(m, n, 4) float32 output local rotations (fetched rows).")):
    setattr(DistributedCrowd, _name, _table(_name, _doc))
