"""A small BVH (Biovision Hierarchy) motion-capture reader and writer, pure numpy.

    >>> from meep_ik.bvh import read_bvh
    >>> clip = read_bvh("/usr/share/assimp/models/BVH/01_01.bvh", scale=0.0564)  # CMU: metres
    >>> clip.skeleton, clip.n_frames, round(clip.fps)
    (Skeleton(31 bones, 21 humanoid), 2752, 120)
    >>> lp, lr = clip.pose(100)          # (n, 3), (n, 4) float32 local pose of frame 100

What is read, and how:

* ``HIERARCHY``: ``ROOT`` / ``JOINT`` blocks (one or more roots) with ``OFFSET x y z`` (the rest
  offset from the parent, multiplied by ``scale``) and ``CHANNELS k name...``; an
  ``End Site`` block holds an ``OFFSET`` only and becomes no bone (its offset is kept in
  :attr:`BVH.end_sites`).  Joint names are the rest of the ``ROOT`` / ``JOINT`` line.
* ``MOTION``: ``Frames: F``, ``Frame Time: t`` and F lines of channel values, the joints'
  channels in hierarchy order (whole lines after the first F are ignored: some exporters
  write one frame more than they count).
* Rotation channels (``Xrotation`` ...) are degrees and apply left to right as *intrinsic*
  rotations: ``CHANNELS 3 Zrotation Yrotation Xrotation`` is ``R = Rz(a) Ry(b) Rx(c)``, the
  same as ``scipy.spatial.transform.Rotation.from_euler("ZYX", [a, b, c], degrees=True)``.
  Any order and any subset of the three axes is accepted.
* Position channels (``Xposition`` ...) are added to the joint's ``OFFSET`` (scaled alike):
  the root's local position is its offset plus its translation channels, in model space.

The rest pose has identity rotations (BVH offsets carry the rig's shape), so the local
rotations of a frame are the channel rotations themselves.  Malformed input raises
ValueError naming the line and what is wrong.

:func:`write_bvh` (and :meth:`BVH.write`) writes a skeleton and frames back, with the
channels a file was read with, so a round trip keeps its layout; rotations become Euler
angles of each joint's channel order (:func:`quaternions_to_euler`), continuous from frame
to frame.
"""
from __future__ import annotations

import os
import sys
from itertools import chain

import numpy as np

from .quat import q_mul
from .skeleton import BoneMapping, Skeleton

__all__ = ["BVH", "read_bvh", "write_bvh", "euler_to_quaternions", "quaternions_to_euler"]

_AXES = {"X": 0, "Y": 1, "Z": 2}
_ROT = {f"{a}rotation": a for a in "XYZ"}
_POS = {f"{a}position": a for a in "XYZ"}
_F32_MAX = 1e38         # offsets and positions beyond this are inf as float32 (or nearly)


def euler_to_quaternions(axes, degrees_values):
    """Quaternions (x, y, z, w) float64 of intrinsic rotations applied left to right.

    ``axes``: a string of ``"X"``, ``"Y"``, ``"Z"`` (e.g. ``"ZYX"``); ``degrees_values``:
    (..., len(axes)) angles in degrees.  Returns (..., 4): ``q = q(axes[0]) * q(axes[1]) * ...``
    (Hamilton product), i.e. the matrix ``R(axes[0]) @ R(axes[1]) @ ...``.
    """
    if not isinstance(axes, str):
        raise TypeError(f"axes: expected a str such as 'ZYX', got {type(axes).__name__}")
    bad = sorted(set(axes.upper()) - set(_AXES))
    if bad:
        raise ValueError(f"axes: {axes!r} has {bad}; use the letters X, Y and Z")
    a = np.asarray(degrees_values, np.float64)
    if a.shape[-1:] != (len(axes),):
        raise ValueError(f"degrees_values: expected last axis {len(axes)}, got shape {a.shape}")
    q = np.zeros(a.shape[:-1] + (4,))
    q[..., 3] = 1.0
    half = np.radians(a) * 0.5
    for k, ax in enumerate(axes.upper()):
        i = _AXES[ax]
        s, c = np.sin(half[..., k]), np.cos(half[..., k])
        # q * (s e_i, c): vector part v*c + w*s*e_i + v x (s e_i); scalar w*c - v_i*s
        v, w = q[..., :3], q[..., 3]
        e = np.zeros(3)
        e[i] = 1.0
        nv = v * c[..., None] + (w * s)[..., None] * e + np.cross(v, e) * s[..., None]
        nw = w * c - v[..., i] * s
        q = np.concatenate([nv, nw[..., None]], axis=-1)
    return q


class BVH:
    """A parsed BVH clip (see :func:`read_bvh`).  Fields:

    * ``skeleton``: :class:`~meep_ik.skeleton.Skeleton` (names, parents, scaled rest offsets,
      identity rest rotations, humanoid tags by :meth:`BoneMapping.from_hierarchy`).
    * ``channels``: per joint a tuple of its channel names, in file order.
    * ``end_sites``: {joint index: (3,) float32 scaled End Site offset}.
    * ``frame_time``: seconds per frame (float); ``fps``: its inverse.
    * ``values``: (F, total channels) float64, the raw MOTION numbers.
    * ``local_positions``: (F, n, 3) float32, per frame the scaled offsets plus any position
      channels; ``local_rotations``: (F, n, 4) float32 unit quaternions (x, y, z, w).
    * ``scale``: the ``scale`` it was read with (:meth:`write` divides by it again).
    """

    def __init__(self, skeleton, channels, end_sites, frame_time, values, local_positions,
                 local_rotations, scale=1.0):
        self.skeleton = skeleton
        self.scale = scale
        self.channels = channels
        self.end_sites = end_sites
        self.frame_time = frame_time
        self.values = values
        self.local_positions = local_positions
        self.local_rotations = local_rotations

    names = property(lambda self: self.skeleton.names, doc="Joint names (tuple of str).")
    parents = property(lambda self: self.skeleton.parents, doc="(n,) int32 parents, -1 root.")
    n_frames = property(lambda self: self.local_positions.shape[0], doc="Number of frames F.")
    fps = property(lambda self: 1.0 / self.frame_time if self.frame_time > 0 else float("inf"),
                   doc="Frames per second (1 / frame_time).")

    def __len__(self):
        return self.n_frames

    def pose(self, frame):
        """Copies ``(local_positions (n, 3), local_rotations (n, 4))`` float32 of one frame
        (C-contiguous, writable: ready for :class:`meep_ik.ecs.Pose`)."""
        return self.local_positions[frame].copy(), self.local_rotations[frame].copy()

    def __repr__(self):
        return (f"BVH({self.skeleton!r}, {self.n_frames} frames at {self.fps:.6g} fps)")

    def write(self, path, local_positions=None, local_rotations=None):
        """Write this clip, or other frames of its skeleton (e.g. IK's output poses, (F, n, 3)
        / (F, n, 4)), as BVH with the channels, End Sites, frame time and scale it was read
        with: a file read and written again keeps its layout (see :func:`write_bvh`)."""
        write_bvh(path, self.skeleton,
                  self.local_positions if local_positions is None else local_positions,
                  self.local_rotations if local_rotations is None else local_rotations,
                  self.frame_time, channels=self.channels, end_sites=self.end_sites,
                  scale=self.scale)


def _tokens(text):
    """(token, line number) pairs of the text, 1-based lines (``Frames:2`` and ``Time:0.03``,
    written without the space some exporters leave out, as two tokens)."""
    out = []
    for no, line in enumerate(text.splitlines(), 1):
        for t in line.split():
            for key in ("Frames:", "Time:"):
                if t.startswith(key) and len(t) > len(key):
                    out.append((key, no))
                    t = t[len(key):]
                    break
            out.append((t, no))
    return out


def _is_text(x):
    """BVH text, not a path: a str with a newline, or starting with the HIERARCHY keyword as
    a whole word (a file named ``hierarchy_walk.bvh`` is a path)."""
    if not isinstance(x, str):
        return False
    head = x.lstrip()
    return "\n" in x or (head[:9].upper() == "HIERARCHY" and (len(head) == 9 or head[9].isspace()))


def read_bvh(path_or_text, scale=1.0) -> BVH:
    """Read a BVH file (a path) or BVH text (a str holding ``HIERARCHY``... or newlines).

    ``scale``: multiplies offsets and position channels (e.g. 0.0564 for the CMU clips'
    units to metres).  Returns a :class:`BVH`.  Raises ValueError ``"BVH line N: ..."`` on
    malformed input (unknown keyword, missing brace, bad number, wrong channel or frame
    counts), FileNotFoundError for a missing file.
    """
    try:
        scale = float(scale)
    except (TypeError, ValueError):
        raise TypeError(f"scale: expected a number > 0, got {scale!r}") from None
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale: expected a finite number > 0, got {scale}")
    if _is_text(path_or_text):
        text = path_or_text.lstrip("\ufeff")
    elif isinstance(path_or_text, (str, os.PathLike)):
        with open(path_or_text, encoding="utf-8-sig") as f:     # (a UTF-8 byte-order mark)
            text = f.read()
    else:
        raise TypeError(f"path_or_text: expected a path or BVH text, got {type(path_or_text).__name__}")
    toks = _tokens(text)
    last_line = text.count("\n") + 1
    pos = 0

    def fail(msg, at=None):
        line = toks[at if at is not None else min(pos, len(toks) - 1)][1] if toks else 1
        if at is None and pos >= len(toks):
            line = last_line
        raise ValueError(f"BVH line {line}: {msg}")

    def take(what):
        nonlocal pos
        if pos >= len(toks):
            fail(f"file ends where {what} was expected")
        t = toks[pos][0]
        pos += 1
        return t

    def number(what, kind=float):
        t = take(what)
        try:
            return kind(t)
        except ValueError:
            fail(f"expected {what}, got {t!r}", pos - 1)

    def offset(who):
        """The three OFFSET numbers of ``who``, finite in float32 once scaled."""
        xyz = [number(f"an OFFSET number of {who}") for _ in range(3)]
        if not all(abs(v * scale) < _F32_MAX for v in xyz):    # (NaN fails too)
            fail(f"the OFFSET of {who}, {xyz} times scale {scale:g}, is not finite in float32",
                 pos - 1)
        return xyz

    def expect(word):
        t = take(repr(word))
        if t != word:
            fail(f"expected {word!r}, got {t!r}", pos - 1)

    names, parents, offsets, channels, end_sites = [], [], [], [], {}
    has_channels = set()

    def joint(parent, keyword_at):
        """Parse a ROOT / JOINT block whose keyword is at toks[keyword_at]; pos is after it."""
        nonlocal pos
        line = toks[keyword_at][1]
        parts = []
        while pos < len(toks) and toks[pos][1] == line and toks[pos][0] != "{":
            parts.append(take("a joint name"))
        if not parts:
            fail(f"{toks[keyword_at][0]} without a joint name", keyword_at)
        name = " ".join(parts)
        if name in names:
            fail(f"joint name {name!r} is used twice", keyword_at)
        me = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(None)
        channels.append(())
        expect("{")
        while True:
            at = pos
            t = take("'}' closing joint " + repr(name))
            if t == "}":
                break
            if t == "OFFSET":
                if offsets[me] is not None:
                    fail(f"joint {name!r} has two OFFSETs", at)
                offsets[me] = offset(repr(name))
            elif t == "CHANNELS":
                if me in has_channels:
                    fail(f"joint {name!r} has two CHANNELS lines", at)
                has_channels.add(me)
                k = number(f"the channel count of {name!r}", int)
                if k < 0:
                    fail(f"negative channel count {k}", at)
                chs = tuple(take(f"channel {i + 1} of {k} of {name!r}") for i in range(k))
                for i, c in enumerate(chs):
                    if c not in _ROT and c not in _POS:
                        fail(f"unknown channel {c!r} of {name!r} (expected X/Y/Z + rotation/"
                             "position)", at + 2 + i)
                if len(set(chs)) != len(chs):
                    fail(f"joint {name!r} lists a channel twice: {list(chs)}", at)
                channels[me] = chs
            elif t == "JOINT":
                joint(me, at)
            elif t == "End":
                if me in end_sites:        # one per joint: a second would overwrite the first
                    fail(f"joint {name!r} has a second End Site", at)
                expect("Site")
                expect("{")
                expect("OFFSET")
                end_sites[me] = np.array(offset(f"the End Site of {name!r}"), np.float64)
                expect("}")
            else:
                fail(f"unexpected {t!r} in joint {name!r} (expected OFFSET, CHANNELS, JOINT, "
                     "End Site or '}')", at)
        if offsets[me] is None:
            fail(f"joint {name!r} has no OFFSET", keyword_at)

    expect("HIERARCHY")
    while True:
        at = pos
        t = take("ROOT or MOTION")
        if t == "ROOT":
            try:
                joint(-1, at)
            except RecursionError:
                fail("joints nested too deeply for Python's recursion limit "
                     f"(sys.getrecursionlimit() = {sys.getrecursionlimit()})", at)
        elif t == "MOTION":
            if not names:
                fail("MOTION before any ROOT joint", at)
            break
        else:
            fail(f"expected ROOT or MOTION, got {t!r}", at)
    expect("Frames:")
    n_frames = number("the frame count after 'Frames:'", int)
    if n_frames < 0:
        fail(f"negative frame count {n_frames}", pos - 1)
    expect("Frame")
    expect("Time:")
    frame_time = number("the frame time after 'Frame Time:'")
    if not np.isfinite(frame_time) or frame_time < 0:
        fail(f"frame time must be finite and >= 0, got {frame_time}", pos - 1)

    width = sum(len(c) for c in channels)
    rest = toks[pos:]
    need = n_frames * width
    if len(rest) > need and (need == 0 or rest[need][1] != rest[need - 1][1]):
        rest = rest[:need]       # whole frame lines beyond 'Frames:' (real files have them): ignored
    nos = np.fromiter((no for _, no in rest), np.int64, len(rest))
    # frames are one line each: every frame's values on one line, one frame per line (a right
    # total with lines of 8 and 10 values would shift values into the wrong channels)
    if len(rest) != need or (need > 0 and not (
            (nos.reshape(n_frames, width) == nos[::width, None]).all()
            and (np.diff(nos[::width]) > 0).all())):
        # name the first frame line whose count is off
        lines = {}
        for no in nos.tolist():
            lines[no] = lines.get(no, 0) + 1
        for i, (no, cnt) in enumerate(sorted(lines.items())):
            if cnt != width:
                raise ValueError(f"BVH line {no}: frame {i} has {cnt} values, expected {width} "
                                 f"(the channels of {len(names)} joints)")
        raise ValueError(f"BVH line {last_line}: 'Frames: {n_frames}' but {len(lines)} frame "
                         f"lines of {width} values follow")
    try:
        values = np.array([t for t, _ in rest], np.float64).reshape(n_frames, width)
    except ValueError:
        bad = next(i for i, (t, _) in enumerate(rest) if not _float_ok(t))
        raise ValueError(f"BVH line {rest[bad][1]}: frame value {rest[bad][0]!r} is not a "
                         "number") from None
    if not np.isfinite(values).all():
        bad = int(np.flatnonzero(~np.isfinite(values.ravel()))[0])
        raise ValueError(f"BVH line {rest[bad][1]}: frame value {rest[bad][0]!r} is not finite")

    off = np.array(offsets, np.float64) * scale
    big = [c for c, chs in enumerate(chain.from_iterable(channels)) if chs in _POS]
    if big:                 # position channels: finite in float32 once scaled and added
        over = ~(np.abs(values[:, big]) * scale < _F32_MAX / 2)
        if over.any():
            i, k = np.argwhere(over)[0]
            t, no = rest[int(i) * width + big[int(k)]]
            raise ValueError(f"BVH line {no}: position value {t!r} (times scale {scale:g}) is "
                             "not finite in float32 once added to its offset (limit 5e37)")
    n = len(names)
    lp = np.broadcast_to(off, (n_frames, n, 3)).copy()
    lr = np.zeros((n_frames, n, 4))
    lr[..., 3] = 1.0
    col = 0
    for j, chs in enumerate(channels):
        rot_axes = "".join(_ROT[c] for c in chs if c in _ROT)
        rot_cols = [col + k for k, c in enumerate(chs) if c in _ROT]
        for k, c in enumerate(chs):
            if c in _POS:
                lp[:, j, _AXES[_POS[c]]] += values[:, col + k] * scale
        if rot_axes:
            lr[:, j] = euler_to_quaternions(rot_axes, values[:, rot_cols])
        col += len(chs)
    skeleton = Skeleton(names, parents, off.astype(np.float32),
                        mapping=BoneMapping.from_hierarchy(names, parents))
    ends = {j: (o * scale).astype(np.float32) for j, o in end_sites.items()}
    return BVH(skeleton, tuple(channels), ends, float(frame_time), values,
               lp.astype(np.float32), lr.astype(np.float32), scale)


def _float_ok(t):
    try:
        float(t)
        return True
    except ValueError:
        return False


def quaternions_to_euler(axes: str, quaternions) -> np.ndarray:
    """Degrees (..., 3) of the intrinsic rotations ``axes`` (three distinct letters of
    ``"XYZ"``, applied left to right) that make the unit quaternions (..., 4) (x, y, z, w):
    the inverse of :func:`euler_to_quaternions`.  The middle angle is in [-90, 90]; at
    +-90 (gimbal lock) the last angle is 0."""
    if not isinstance(axes, str) or len(axes) != 3 or sorted(axes.upper()) != ["X", "Y", "Z"]:
        raise ValueError(f"axes: expected three distinct letters of XYZ such as 'ZYX', got "
                         f"{axes!r}")
    q = np.asarray(quaternions, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    R = _matrix(q)
    i, j, k = (_AXES[a] for a in axes.upper())
    s = 1.0 if (j - i) % 3 == 1 else -1.0          # cyclic order (XYZ, YZX, ZXY) or not
    # R = Ri(a) Rj(b) Rk(c): R[i, k] = s sin b, and a, c from the i-row and k-column
    sb = np.clip(s * R[..., i, k], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    lock = np.abs(sb) > 1.0 - 1e-12
    if lock.any():
        # Rk(c) = I: Ri(a) = R Rj(b)^-1, its angle from the rows after i (cyclically)
        j2, k2 = (i + 1) % 3, (i + 2) % 3
        half = 0.5 * b[lock]
        qb = np.zeros(half.shape + (4,))
        qb[..., j] = -np.sin(half)
        qb[..., 3] = np.cos(half)
        M = _matrix(q_mul(q[lock], qb))
        a[lock] = np.arctan2(M[..., k2, j2], M[..., j2, j2])
        c[lock] = 0.0
    return np.degrees(np.stack([a, b, c], axis=-1))


def _matrix(q):
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)],
                    -2)


_DEFAULT_ROOT = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
_DEFAULT_JOINT = ("Zrotation", "Yrotation", "Xrotation")


def write_bvh(path: str | os.PathLike, skeleton: Skeleton, local_positions, local_rotations,
              frame_time: float, *, channels=None, end_sites=None, scale: float = 1.0) -> None:
    """Write a skeleton and its frames as a BVH file.

    ``skeleton``: a :class:`~meep_ik.skeleton.Skeleton` (its rest local positions are the
    OFFSETs; its rest rotations must be identity, as BVH has none).  ``local_positions`` /
    ``local_rotations``: (F, n, 3) / (F, n, 4) (x, y, z, w) local poses.  ``frame_time``:
    seconds per frame.  ``channels``: per joint its channel names (default: roots
    ``Xposition Yposition Zposition Zrotation Yrotation Xrotation``, others
    ``Zrotation Yrotation Xrotation``); each joint's rotation channels are all three axes or
    none, and a joint without position channels must keep its OFFSET.  ``end_sites``:
    {joint: (3,) offset} for leaves (default: zero).  ``scale``: the unit (offsets and
    positions are divided by it, as :func:`read_bvh` multiplies).  Joints are written
    depth first, children in index order (the order :func:`read_bvh` reads them in).
    Raises ValueError naming the joint and frame that cannot be written.
    """
    if not isinstance(skeleton, Skeleton):
        raise TypeError(f"skeleton: expected a meep_ik.skeleton.Skeleton, got "
                        f"{type(skeleton).__name__}")
    n = len(skeleton)
    lp = np.asarray(local_positions, np.float64)
    lr = np.asarray(local_rotations, np.float64)
    if lp.ndim != 3 or lp.shape[1:] != (n, 3) or lr.shape != lp.shape[:2] + (4,):
        raise ValueError(f"local_positions / local_rotations: expected (F, {n}, 3) and "
                         f"(F, {n}, 4), got {lp.shape} and {lr.shape}")
    if not (np.isfinite(lp).all() and np.isfinite(lr).all()):
        raise ValueError("local_positions / local_rotations: contain NaN or inf")
    frame_time = float(frame_time)
    if not (frame_time > 0 and np.isfinite(frame_time)):
        raise ValueError(f"frame_time: expected seconds > 0, got {frame_time}")
    scale = float(scale)
    if not (scale > 0 and np.isfinite(scale)):
        raise ValueError(f"scale: expected a finite number > 0, got {scale}")
    if not np.allclose(skeleton.rest_rotations, [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError("skeleton: BVH has no rest rotations; its rest local rotations must "
                         "be identity")
    parents = [int(p) for p in skeleton.parents]
    if channels is None:
        channels = [_DEFAULT_ROOT if p < 0 else _DEFAULT_JOINT for p in parents]
    channels = [tuple(c) for c in channels]
    if len(channels) != n:
        raise ValueError(f"channels: expected one tuple per joint ({n}), got {len(channels)}")
    offsets = skeleton.rest_positions.astype(np.float64)
    F = lp.shape[0]
    cols = {}
    for jnt, chs in enumerate(channels):
        unknown = [c for c in chs if c not in _ROT and c not in _POS]
        if unknown:
            raise ValueError(f"channels: joint {skeleton.names[jnt]!r}: unknown {unknown}")
        rot = "".join(_ROT[c] for c in chs if c in _ROT)
        if rot and len(rot) != 3:
            raise ValueError(f"channels: joint {skeleton.names[jnt]!r} has rotation channels "
                             f"{rot!r}; write all three axes (or none)")
        # continuous from frame to frame (no jump of 360 degrees between neighbours)
        deg = (np.degrees(np.unwrap(np.radians(quaternions_to_euler(rot, lr[:, jnt])), axis=0))
               if rot else None)
        if not rot:
            angle = 2 * np.arccos(np.clip(np.abs(lr[:, jnt, 3]) /
                                          np.linalg.norm(lr[:, jnt], axis=-1), 0, 1))
            if (angle > 1e-5).any():
                f = int(np.argmax(angle > 1e-5))
                raise ValueError(f"joint {skeleton.names[jnt]!r}, frame {f}: rotated, but it "
                                 "has no rotation channels")
        pos = lp[:, jnt] - offsets[jnt]
        moved = [a for a in range(3) if f"{'XYZ'[a]}position" not in chs]
        if moved and (np.abs(pos[:, moved]) > 1e-5 * max(1.0, np.abs(offsets[jnt]).max())).any():
            f = int(np.argmax((np.abs(pos[:, moved]) > 1e-5).any(axis=1)))
            raise ValueError(f"joint {skeleton.names[jnt]!r}, frame {f}: moved off its OFFSET "
                             "along an axis it has no position channel for")
        out = []
        r = 0
        for c in chs:
            if c in _POS:
                out.append(pos[:, _AXES[_POS[c]]] / scale)
            else:
                out.append(deg[:, r])
                r += 1
        cols[jnt] = out
    children = [[] for _ in range(n)]
    for b, p in enumerate(parents):
        if p >= 0:
            children[p].append(b)
    ends = {} if end_sites is None else {int(k): np.asarray(v, np.float64)
                                         for k, v in end_sites.items()}
    lines, order = ["HIERARCHY"], []

    def num(v):
        return f"{v:.9g}"

    def block(b, depth):
        pad = "  " * depth
        kind = "ROOT" if parents[b] < 0 else "JOINT"
        lines.append(f"{pad}{kind} {skeleton.names[b]}")
        lines.append(pad + "{")
        o = offsets[b] / scale
        lines.append(f"{pad}  OFFSET {num(o[0])} {num(o[1])} {num(o[2])}")
        chs = channels[b]
        lines.append(f"{pad}  CHANNELS {len(chs)}" + "".join(" " + c for c in chs))
        order.append(b)
        for ch in children[b]:
            block(ch, depth + 1)
        if not children[b]:
            e = ends.get(b, np.zeros(3)) / scale
            lines.append(f"{pad}  End Site")
            lines.append(pad + "  {")
            lines.append(f"{pad}    OFFSET {num(e[0])} {num(e[1])} {num(e[2])}")
            lines.append(pad + "  }")
        lines.append(pad + "}")

    for b in range(n):
        if parents[b] < 0:
            block(b, 0)
    lines += ["MOTION", f"Frames: {F}", f"Frame Time: {num(frame_time)}"]
    table = [c for b in order for c in cols[b]]
    values = np.stack(table, axis=1) if table else np.zeros((F, 0))
    for row in values:
        lines.append(" ".join(num(v) for v in row))
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")
