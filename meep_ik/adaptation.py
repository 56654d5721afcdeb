"""Terrain adaptation: what a crowd's feet do on real ground (``docs/adaptation.md``).

An :class:`Adaptation` is the set of options of a :class:`~meep_ik.crowd.Crowd` frame that
make animated characters walk on terrain the clip was not captured on:

* **ground-relative placement**: each ankle keeps the height above the ground that it had
  above the animation's floor (measured along the ground normal), moved straight up or down
  (no sideways push: a foot does not skate on a slope);
* **hip adjustment**: the pelvis goes down as far as the lowest placed foot (so both legs
  reach and the lower one keeps its animated bend), never above the animation, smoothed and
  rate-limited;
* **foot locking**: plants detected from the animation (ankle near its lowest height and
  slow, with hysteresis) or given per foot; a planted foot stays where it landed (in the
  ground plane), blending in and out, and lets go when the leg cannot reach;
* **ground-relative feet**: the foot keeps its animated rotation and gains only the tilt
  from up to the ground normal (the clip's heel-toe roll is kept), rate-limited; Meep's
  1BSA axis-to-normal alignment stays available;
* **knee damping**: a target near full extension is approached softly (soft IK), above
  the animation's own extension only;
* **heel and toe contacts**: a second ray under the toe; the foot lies along the ground
  from the heel's contact to the toe's;
* **leaning** (off by default): the upper body leans into the slope.

Every option can be turned off; the defaults are what a walking crowd needs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from . import _validate as V

__all__ = ["Adaptation", "ContactQuality", "contact_quality"]

_LOCK = {None: 0, "auto": 1, "channels": 2}
_FEET = {None: 0, "ground": 1, "align": 2}


@dataclass(frozen=True)
class Adaptation:
    """Options of the terrain-adapted crowd frame (``Crowd(..., adaptation=Adaptation())``).

    ``hips``: lower the pelvis so both feet reach; the drop follows the lowest placed foot as
    a critically damped follower of time constant ``hip_smoothing`` (s, 0: none), going
    lower at once (within ``hip_speed``) where a foot could not reach otherwise;
    ``hip_speed`` (m/s): the most the drop changes per second.

    ``lock``: ``"auto"`` (plants detected from the animation), ``"channels"`` (the caller
    sets ``crowd.plant_channels[i, leg]`` each frame) or None (no locking).  A foot plants
    when its animated ankle is at most ``plant_height`` (m) above the lowest height it has
    had and moves slower than ``plant_speed`` (m/s, in the ground plane), and is released
    above ``release_height`` or faster than ``release_speed``; ``lock_blend`` (s): the time
    the lock takes to blend in and out.

    ``feet``: ``"ground"`` (the animated foot rotation tilted from up onto the ground
    normal), ``"align"`` (Meep's 1BSA: the foot's axis turned onto the normal) or None (the
    foot's local rotation as animated); ``foot_rate`` (rad/s): the most the ground tilt turns
    per second.  ``knee_soften``: the fraction of the leg's reach over which a target beyond
    the animation's own extension is approached softly (0: none).  ``toes``: a second
    vertical ray under each foot's toe (its child bone tagged as a toe, or its only child;
    legs without one keep the single contact): the foot's ground is then the ankle's normal
    across the foot and the chord from the heel's ground to the toe's along it, so a foot
    across a crease rests on both (on planar ground nothing changes).  ``lean`` (0 to 1,
    default 0: off): the upper body (the pelvis's children on no leg) leans into the slope
    by that fraction of the feet's ground slope, turning at most ``foot_rate``.
    """

    hips: bool = True
    hip_speed: float = 1.0
    hip_smoothing: float = 0.1
    lock: str | None = "auto"
    plant_height: float = 0.03
    plant_speed: float = 0.3
    release_height: float = 0.05
    release_speed: float = 0.6
    lock_blend: float = 0.1
    feet: str | None = "ground"
    foot_rate: float = 10.0
    knee_soften: float = 0.02
    toes: bool = True
    lean: float = 0.0

    def __post_init__(self):
        V.flag("hips", self.hips)
        V.flag("toes", self.toes)
        for name in ("hip_speed", "hip_smoothing", "plant_height", "plant_speed",
                     "release_height", "release_speed", "lock_blend", "foot_rate"):
            V.real(name, getattr(self, name), minimum=0.0)
        V.real("knee_soften", self.knee_soften, minimum=0.0, maximum=1.0)
        V.real("lean", self.lean, minimum=0.0, maximum=1.0)
        if self.lock not in _LOCK:
            raise ValueError(f"lock: expected 'auto', 'channels' or None, got {self.lock!r}")
        if self.feet not in _FEET:
            raise ValueError(f"feet: expected 'ground', 'align' or None, got {self.feet!r}")
        if self.release_height < self.plant_height:
            raise ValueError(f"release_height ({self.release_height}) must be >= plant_height "
                             f"({self.plant_height}): a foot would plant and release at once")
        if self.release_speed < self.plant_speed:
            raise ValueError(f"release_speed ({self.release_speed}) must be >= plant_speed "
                             f"({self.plant_speed}): a foot would plant and release at once")

    def _opts(self, pelvis, dt):
        """The kernel's ``Opts`` for one frame (``dt`` seconds, 0 for a cut)."""
        from ._kernels.adaptation import Opts
        return Opts(bool(self.hips), float(self.hip_speed), float(self.hip_smoothing),
                    _LOCK[self.lock], float(self.plant_height), float(self.plant_speed),
                    float(self.release_height), float(self.release_speed),
                    float(self.lock_blend), _FEET[self.feet], float(self.foot_rate),
                    float(self.knee_soften), bool(self.toes), float(self.lean), float(dt),
                    int(pelvis))

    @classmethod
    def off(cls):
        """Every option off: ground-relative placement alone (feet left as animated)."""
        return cls(hips=False, lock=None, feet=None, knee_soften=0.0, toes=False)

    def __repr__(self):
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        return "Adaptation(" + ", ".join(f"{k}={v!r}" for k, v in d.items()) + ")"


class ContactQuality(NamedTuple):
    """How feet meet the ground over a played clip, at the frames where the source foot is
    planted (see :func:`contact_quality`).  Distances in metres."""
    planted: int                #: planted foot-frames measured
    sole_median: float          #: |sole-to-ground error|: median, 95th percentile, max
    sole_p95: float
    sole_max: float
    placed: float               #: fraction with |error| < 1 cm
    slide: float                #: planted ankles' mean path per frame on the ground plane
    source_slide: float         #: the same for the source (the clip's own slide)

    def __str__(self):
        return (f"{self.planted} planted foot-frames: sole off the ground median "
                f"{self.sole_median * 100:.2f} cm, p95 {self.sole_p95 * 100:.2f} cm, max "
                f"{self.sole_max * 100:.2f} cm; {self.placed * 100:.1f}% within 1 cm; planted "
                f"ankles slide {self.slide * 1e3:.2f} mm/frame (the clip: "
                f"{self.source_slide * 1e3:.2f})")


def contact_quality(terrain, source, output, floor, dt: float, up=(0.0, 1.0, 0.0),
                    height: float = 0.02, speed: float = 0.2) -> ContactQuality:
    """Contact figures of a clip played over ``terrain``, before vs after IK.

    ``source`` / ``output``: (F, m, L, 3) world ankle positions per frame, character and
    leg, of the animated and the output pose; ``floor``: (F, m) the height (along ``up``) of
    each character's animation floor (its root position's); ``dt``: seconds per frame.

    A source foot is planted where its ankle is within ``height`` of the lowest it gets
    above the floor and slower than ``speed`` (m/s) in the ground plane.  There, the sole
    error is the output ankle's height over the ground under it (along the ground normal)
    minus the source ankle's height over its floor: 0 for a foot that meets the ground as
    the clip's foot met its floor.  ``slide`` / ``source_slide``: the planted ankles' mean
    path per frame in the ground plane, output and source (locks hold feet: less)."""
    up = np.asarray(up, np.float64)
    src = np.asarray(source, np.float64)
    outp = np.asarray(output, np.float64)
    floor = np.asarray(floor, np.float64)
    if src.ndim != 4 or src.shape[-1] != 3 or outp.shape != src.shape:
        raise ValueError(f"source / output: expected two (frames, characters, legs, 3) arrays "
                         f"of one shape, got {src.shape} and {outp.shape}")
    if floor.shape != src.shape[:2]:
        raise ValueError(f"floor: expected (frames, characters) = {src.shape[:2]}, got "
                         f"{floor.shape}")
    h = src @ up - floor[:, :, None]
    flat = src - (src @ up)[..., None] * up
    v = np.full(h.shape, np.inf)
    v[1:] = np.linalg.norm(np.diff(flat, axis=0), axis=-1) / dt
    planted = (h <= h.min(axis=0, keepdims=True) + height) & (v <= speed)
    pts = outp.reshape(-1, 3)
    hits = terrain.raycast(pts + 100.0 * up, np.tile(-up, (len(pts), 1)))
    g = hits.point.reshape(src.shape)
    n = hits.normal.reshape(src.shape)
    err = np.abs(np.einsum("fmlc,fmlc->fml", outp - g, n) - h)
    err = np.where(hits.hit.reshape(h.shape), err, np.inf)[planted]
    both = planted[1:] & planted[:-1]
    oflat = outp - (outp @ up)[..., None] * up
    k = max(int(both.sum()), 1)
    path_o = np.linalg.norm(np.diff(oflat, axis=0), axis=-1)[both].sum() / k
    path_s = np.linalg.norm(np.diff(flat, axis=0), axis=-1)[both].sum() / k
    if not err.size:
        return ContactQuality(0, *(math.nan,) * 6)
    return ContactQuality(int(err.size), float(np.median(err)), float(np.percentile(err, 95)),
                          float(err.max()), float(np.mean(err < 0.01)), float(path_o),
                          float(path_s))
