"""The main job (``python -m meep_ik``) on an embedded default scene, and its pieces.

1. A 6-joint arm reaching a target with FABRIK (positions and rotations).
2. A crowd of 10,000 identical 8-joint chains solved in one batched FABRIK call.
3. A crowd's legs on rolling procedural ground: one frame of batched contact raycasts,
   two-bone legs and one-bone foot alignment, checked by forward kinematics.
4. The same through the ECS layer (``InverseKinematicsSystem``).
5. Terrain adaptation: a crowd walking a procedural clip over the hills, the contact
   figures of the clip as it is, of Meep's recipe and of ``Adaptation()``.

``legs_on_terrain`` is reusable with any height grid (``examples/crowd_on_terrain.py`` runs it
on a real elevation model).
"""
import time

import numpy as np


def _r(a, nd=3):
    return [round(float(v), nd) for v in np.ravel(a)]


def _arm_demo(out):
    from meep_ik import fabrik_solve

    f = np.float32
    lengths = np.array([0.30, 0.28, 0.25, 0.20, 0.12], f)           # metres, root first
    positions = np.zeros((6, 3), f)
    positions[1:, 1] = np.cumsum(lengths)                          # straight up along +Y
    rotations = np.tile(np.array([0, 0, 0, 1], f), (6, 1))         # identity, x y z w
    origin = positions[0].copy()
    target = np.array([0.55, 0.60, 0.35], f)
    before = positions.copy()
    res = fabrik_solve(positions, rotations, lengths, origin, target, max_iterations=20)
    out(f"FABRIK arm: {len(positions)} joints, bone lengths {_r(lengths)} m")
    out(f"  target {_r(target)}  reached in {res.iterations} passes, "
        f"tip error {np.sqrt(res.distance_sq) * 1000:.3f} mm")
    for j, (p0, p1, q) in enumerate(zip(before, positions, rotations)):
        out(f"  joint {j}: {_r(p0)} -> {_r(p1)}  rotation {_r(q)}")
    kept = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ok = bool(np.allclose(kept, lengths, rtol=1e-5))
    out(f"  bone lengths after: {_r(kept, 5)} (kept: {ok})")
    return ok and np.sqrt(res.distance_sq) < 5e-4


def _crowd_demo(out):
    from meep_ik import fabrik_solve_batch

    f = np.float32
    rng = np.random.default_rng(7)
    m, n = 10_000, 8
    lengths = np.full(n - 1, 0.25, f)
    positions = np.zeros((m, n, 3), f)
    positions[:, :, 1] = np.arange(n) * 0.25
    origins = np.zeros((m, 3), f)
    d = rng.normal(size=(m, 3))
    targets = (d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.3, 2.0, (m, 1))).astype(f)
    start = positions.copy()
    fabrik_solve_batch(positions, lengths, origins, targets, 10)   # first call loads the kernel
    positions[:] = start
    t0 = time.perf_counter()
    res = fabrik_solve_batch(positions, lengths, origins, targets, 10)
    dt = time.perf_counter() - t0
    reach = lengths.sum()
    reachable = np.linalg.norm(targets, axis=1) <= reach
    err = np.sqrt(res.distance_sq)
    out(f"FABRIK crowd: {m} chains x {n} joints, one batched call, {dt * 1e3:.2f} ms "
        f"({dt / m * 1e9:.0f} ns per chain)")
    out(f"  reachable targets: {int(reachable.sum())}, median tip error {np.median(err[reachable]) * 1000:.4f} mm, "
        f"mean passes {res.iterations[reachable].mean():.2f}")
    straight = bool((res.iterations[~reachable] == 0).all())
    out(f"  unreachable targets: {int((~reachable).sum())}, chains laid straight toward them "
        f"(0 passes: {straight})")
    return straight and np.median(err[reachable]) < 1e-3


def legs_on_terrain(heights, spacing, characters, out=print, label="procedural ground"):
    """One frame of feet on the ground for ``characters`` two-legged characters.

    ``heights`` (nx, nz) float32 grid, ``heights[i, k]`` at x = i * spacing, z = k * spacing.
    Each leg (hip A, knee B, ankle C) starts in a straight-down rest pose with the hips 0.9 m
    above the ground under them; the frame is ``terrain_contacts`` (ray 1 hip -> ankle, ray 2
    back along the normal, contact lifted by the ankle height), ``two_bone_ik_batch`` (knee
    toward a pole in front, blended by the contact influence) and ``align_bones`` (foot up axis
    onto the ground normal).  Prints what it did; returns (ankle errors of the reaching legs,
    foot tilts in degrees of the placed legs, contacts, foot rotations).
    """
    from meep_ik import Terrain, align_bones, terrain_contacts, two_bone_ik_batch
    from meep_ik.two_bone import MISSED
    from meep_ik.quat import q_conj, q_mul, q_rotate

    f32 = np.float32
    ground = Terrain.from_heightfield(heights, spacing=spacing)
    rng = np.random.default_rng(3)
    n = 2 * characters
    thigh, shin, ankle_height = 0.45, 0.45, 0.08
    size_x, size_z = spacing * (heights.shape[0] - 1), spacing * (heights.shape[1] - 1)
    xz = rng.uniform([5.0, 5.0], [size_x - 5.0, size_z - 5.0], (characters, 2)).astype(f32)
    xz = np.repeat(xz, 2, axis=0)
    xz[0::2, 0] -= 0.1                                  # hips 0.2 m apart
    xz[1::2, 0] += 0.1
    down = np.tile(np.array([0, -1, 0], f32), (n, 1))
    top = float(heights.max()) + 10.0
    under = ground.raycast(np.column_stack([xz[:, 0], np.full(n, top, f32), xz[:, 1]]).astype(f32), down)
    A = np.column_stack([xz[:, 0], under.point[:, 1] + f32(0.9), xz[:, 1]]).astype(f32)
    B = A - np.array([0, thigh, -0.02], f32)            # knees a little forward: a bend plane
    C = A - np.array([0, thigh + shin, 0], f32)
    pole = A + np.array([0, -0.4, 1.0], f32)            # knees point forward (+Z)
    ident = np.tile(np.array([0, 0, 0, 1], f32), (n, 1))
    a_gr, b_gr = ident.copy(), ident.copy()             # rest pose: world rotations identity
    a_lr, b_lr, feet = ident.copy(), ident.copy(), ident.copy()
    up = np.array([0, 1, 0], f32)
    parent = q_mul(a_gr, q_conj(a_lr))                 # world rotation of each hip's parent

    def frame():
        # IK post-processes the animated pose: every frame starts from it (here the rest pose)
        a_lr[:], b_lr[:], feet[:] = ident, ident, ident
        c = terrain_contacts(ground, A, C, f32(thigh + shin), offset=ankle_height, distance=(0.0, 0.1))
        s = two_bone_ik_batch(A, B, C, c.point, 0.001, a_gr, b_gr, a_lr, b_lr, pole=pole, weight=c.influence)
        align_bones(feet, up, c.normal, strength=1.0, influence=c.influence, limit=0.6 * np.pi)
        return c, s

    t0 = time.perf_counter()
    frame()                                             # first frame: loads the kernels
    t1 = time.perf_counter()
    contacts, status = frame()
    dt = time.perf_counter() - t1

    # forward kinematics of the local rotations that were written
    A_w = q_mul(parent, a_lr)
    B_w = q_mul(A_w, b_lr)
    B2 = A + q_rotate(A_w, q_rotate(q_conj(a_gr), B - A))
    C2 = B2 + q_rotate(B_w, q_rotate(q_conj(b_gr), C - B))
    placed = contacts.hit & (contacts.influence > 0.999)
    reached = placed & ((status & MISSED) == 0)
    err = np.linalg.norm(C2 - contacts.point, axis=1)
    foot_up = q_rotate(feet.astype(float), np.broadcast_to(up, (n, 3)).astype(float))
    nrm = contacts.normal.astype(float)                 # angle by atan2 in float64
    tilt = np.degrees(np.arctan2(np.linalg.norm(np.cross(foot_up, nrm), axis=1), np.sum(foot_up * nrm, axis=1)))
    slope = np.degrees(np.arccos(np.clip(nrm[:, 1], -1, 1)))
    out(f"Feet on {label} ({heights.shape[0]} x {heights.shape[1]} samples, {spacing} m): "
        f"{characters} characters, {n} legs, one frame in {dt * 1e3:.2f} ms ({dt / n * 1e9:.0f} ns per leg; "
        f"first frame {(t1 - t0) * 1e3:.0f} ms)")
    hit = contacts.hit
    out(f"  contacts: {int(hit.sum())} hits, full influence on {int(placed.sum())} legs; ground slope "
        f"under the feet: median {np.median(slope[hit]):.1f} deg, max {slope[hit].max():.1f} deg")
    out(f"  legs reaching their contact: {int(reached.sum())}; ankle-to-contact error by forward kinematics: "
        f"median {np.median(err[reached]) * 1e3:.4f} mm, max {err[reached].max() * 1e3:.4f} mm")
    out(f"  feet on the ground normal: median tilt {np.median(tilt[placed]):.2e} deg, max {tilt[placed].max():.2e} deg")
    return err[reached], tilt[placed], contacts, feet


def ecs_crowd(heights, spacing, characters, out=print):
    """One ECS frame: ``characters`` humanoids (``humanoid_skeleton``), each with 2BIK and
    1BSA on both feet, on the ground ``heights``; ``InverseKinematicsSystem.update`` solves all
    of them in one batch per solver.  Checks each placed ankle against its contact point by
    forward kinematics of the output pose.  Returns the ankle errors (m) of the placed feet
    (full weight, reached) and the number of feet written."""
    from meep_ik import Terrain
    from meep_ik.ecs import IKConstraint, InverseKinematics, InverseKinematicsSystem, Mesh, World
    from meep_ik.skeleton import humanoid_skeleton
    from meep_ik.two_bone import MISSED

    world = World(terrain=Terrain.from_heightfield(heights, spacing=spacing))
    system = world.add_system(InverseKinematicsSystem())
    rig = humanoid_skeleton()
    rng = np.random.default_rng(5)
    size = spacing * (np.array(heights.shape) - 1)
    xz = rng.uniform(3.0, size - 3.0, (characters, 2))
    top = float(heights.max()) + 10.0
    ground = world.terrain.raycast(np.column_stack([xz[:, 0], np.full(characters, top), xz[:, 1]]),
                                   np.tile([0.0, -1.0, 0.0], (characters, 1)))
    meshes = []
    for i in range(characters):
        ik = InverseKinematics([IKConstraint(f"foot-{side}", solver, offset=0.06, distance=(0.0, 0.3))
                                for side in ("left", "right") for solver in ("2BIK", "1BSA")])
        mesh = Mesh(rig, position=(xz[i, 0], ground.point[i, 1], xz[i, 1]))  # rig origin: its feet
        meshes.append(mesh)
        world.create_entity(mesh, ik)
    world.update(1 / 60)                                # first frame: loads the kernels
    t0 = time.perf_counter()
    world.update(1 / 60)
    dt = time.perf_counter() - t0
    rep = system.frame.reports["2BIK"]
    feet = [rig.bone_by_type(f"foot-{s}") for s in ("left", "right")]
    ankles = np.array([m.world_pose(dtype=np.float64)[0][feet] for m in meshes]).reshape(-1, 3)
    # problems are queued entity by entity in constraint order: left, then right foot
    placed = rep.written & (rep.weight > 0.999) & ((rep.status & MISSED) == 0)
    err = np.linalg.norm(ankles - rep.contacts.point, axis=1)[placed]
    out(f"ECS crowd: {characters} humanoids x 4 constraints (2BIK + 1BSA per foot), one "
        f"InverseKinematicsSystem.update in {dt * 1e3:.1f} ms ({dt / characters * 1e6:.1f} us per entity)")
    out(f"  feet placed: {int(rep.written.sum())} of {2 * characters}; ankle-to-contact error by "
        f"forward kinematics of the output pose: max {err.max() * 1e3:.4f} mm")
    return err, int(rep.written.sum())


def walk_clip(skeleton, frames, fps=60.0, period=1.0, stride=0.4, hip=0.9):
    """A procedural in-place walk for ``humanoid_skeleton``: (F, n, 3) / (F, n, 4) float32
    local poses and the root travel per frame (F,) along +Z (metres), for ``frames`` at
    ``fps``.  Each stance foot slides back by ``stride`` over 60% of the ``period`` (so it
    stays put in the world while the root travels), then swings forward with a 6 cm lift;
    thighs and shins come from planar two-bone IK (knees forward), feet kept flat."""
    sk = skeleton
    lp = np.tile(sk.rest_positions, (frames, 1, 1)).astype(np.float32)
    lr = np.tile(sk.rest_rotations, (frames, 1, 1)).astype(np.float32)
    t = np.arange(frames) / fps
    speed = stride / (0.6 * period)
    lp[:, 0, 1] = hip + 0.01 * np.cos(4 * np.pi * t / period)             # a little bob
    ankle = float(sk.rest_world()[0][sk.bone_by_type("foot-left"), 1])   # rest ankle height
    for side, shift in (("left", 0.0), ("right", 0.5)):
        a, b, c = sk.chain(sk.bone_by_type(f"foot-{side}"), 3)
        p = (t / period + shift) % 1.0
        stance = p < 0.6
        q = np.where(stance, p / 0.6, (p - 0.6) / 0.4)
        z = np.where(stance, stride / 2 - stride * q, -stride / 2 + stride * q)
        y = ankle + np.where(stance, 0.0, 0.06 * np.sin(np.pi * q))
        # in the leg's plane (y, z) from the hip joint: two-link IK, the knee forward
        r1, r2 = sk.rest_positions[b].astype(np.float64), sk.rest_positions[c].astype(np.float64)
        l1, l2 = np.hypot(r1[1], r1[2]), np.hypot(r2[1], r2[2])
        ty = y - (lp[:, 0, 1] + sk.rest_positions[a, 1])
        d = np.minimum(np.hypot(ty, z), l1 + l2 - 1e-4)
        phi = np.arctan2(z, ty)
        beta = np.arccos(np.clip((l1 * l1 + d * d - l2 * l2) / (2 * l1 * d), -1.0, 1.0))
        f1 = phi - beta
        ky, kz = l1 * np.cos(f1), l1 * np.sin(f1)
        f2 = np.arctan2(z - kz, ty - ky)
        th_a = f1 - np.arctan2(r1[2], r1[1])
        th_b = f2 - np.arctan2(r2[2], r2[1]) - th_a
        for bone, th in ((a, th_a), (b, th_b), (c, -(th_a + th_b))):
            lr[:, bone] = np.c_[np.sin(th / 2), 0 * th, 0 * th, np.cos(th / 2)]
    return lp, lr, speed * t


def play_on_terrain(skeleton, lp, lr, travel, terrain, characters, frames, adaptation, fps,
                    extent, seed=7, step=1, offset=0.0, keep=False, progress=None,
                    **crowd_options):
    """A :class:`~meep_ik.Crowd` of ``characters`` playing one clip (local poses ``lp`` /
    ``lr`` (F, n, ·), root ``travel`` (F, 2) in the clip's x z or (F,) along +Z) over
    ``terrain``, each from its own start frame, heading and place in ``extent`` (lo, hi of
    x and z), the clip's floor on the ground under its root; ``adaptation`` (None: Meep's
    frame); ``offset``: both solvers' (the ankle height, for Meep's frame).  Returns (source ankles, output ankles, floors, seconds per frame), the ankles
    (frames, characters, legs, 3) world by forward kinematics of the animated and output
    poses."""
    from meep_ik import Crowd

    rng = np.random.default_rng(seed)
    c = Crowd(skeleton, characters, terrain=terrain, adaptation=adaptation, **crowd_options)
    c.two_bone.offset = c.one_bone.offset = offset
    travel = np.asarray(travel, np.float64)
    if travel.ndim == 1:
        travel = np.c_[np.zeros_like(travel), travel]
    start = rng.integers(0, len(lp) - step * frames, characters)
    yaw = rng.uniform(-np.pi, np.pi, characters)
    origin = rng.uniform(extent[0], extent[1], (characters, 2))
    cy, sy = np.cos(yaw), np.sin(yaw)
    c.root_rotations[:] = np.c_[0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)]
    feet = c.leg_bones[:, 2]
    down = np.tile([0.0, -1.0, 0.0], (characters, 1))
    top = 1e4
    src, res, floors, times = [], [], [], []
    kept = {k: [] for k in ("lp", "lr", "out_p", "out_r", "root_p", "root_r")}
    for f in range(frames):
        k = start + step * f
        d = travel[k] - travel[start]
        x = origin[:, 0] + cy * d[:, 0] + sy * d[:, 1]
        z = origin[:, 1] - sy * d[:, 0] + cy * d[:, 1]
        g = terrain.raycast(np.c_[x, np.full(characters, top), z], down)
        c.animated_positions[:] = lp[k]
        c.animated_rotations[:] = lr[k]
        c.root_positions[:] = np.c_[x, g.point[:, 1], z]
        t0 = time.perf_counter()
        c.update(step / fps)
        times.append(time.perf_counter() - t0)
        rp, rr = c.root_positions, c.root_rotations
        ps, _ = skeleton.forward_kinematics(c.animated_positions, c.animated_rotations, rp, rr,
                                            dtype=np.float64)
        po, _ = skeleton.forward_kinematics(c.pose_positions, c.pose_rotations, rp, rr,
                                            dtype=np.float64)
        src.append(ps[:, feet])
        res.append(po[:, feet])
        floors.append(rp[:, 1].copy())
        if keep:
            for k, a in (("lp", c.animated_positions), ("lr", c.animated_rotations),
                         ("out_p", c.pose_positions), ("out_r", c.pose_rotations),
                         ("root_p", rp), ("root_r", rr)):
                kept[k].append(a.copy())
        if progress is not None:
            progress(f)
    out = (np.array(src), np.array(res), np.array(floors),
           float(np.median(times[1:])) if len(times) > 1 else float(times[0]))
    return out + ({k: np.array(v) for k, v in kept.items()},) if keep else out


def load_motion(bvh=None, gltf=None, scale=None, fps=60.0):
    """The clip a crowd plays: ``(skeleton, local positions (F, n, 3), local rotations
    (F, n, 4), root travel (F, 2) in the clip's x z, frames per second, label)``.

    From a BVH file (``scale``: metres per unit; None: guessed so the legs are ~0.9 m), a
    glTF file (its first animation) or, with neither, ``walk_clip`` on ``humanoid_skeleton``.
    A clip faster than ``fps`` is played at about ``fps`` (every k-th frame).  The root
    joint's horizontal travel moves into the returned travel (the root position), its
    height stays.  ValueError for a file whose rig has no legs or that has no motion.
    """
    from meep_ik.skeleton import humanoid_skeleton

    if bvh is not None and gltf is not None:
        raise ValueError("give --bvh or --gltf, not both")
    if bvh is None and gltf is None:
        sk = humanoid_skeleton()
        lp, lr, z = walk_clip(sk, 600, fps)
        return sk, lp, lr, np.c_[np.zeros_like(z), z], fps, "a procedural walk"
    if bvh is not None:
        from meep_ik.bvh import read_bvh

        clip = read_bvh(bvh, scale=1.0 if scale is None else scale)
        if scale is None:
            s = 0.9 / max(_leg_length(clip.skeleton, bvh), 1e-9)
            if not 0.5 < s < 2.0:
                clip = read_bvh(bvh, scale=s)
        sk, lp, lr, rate, label = (clip.skeleton, clip.local_positions, clip.local_rotations,
                                   clip.fps, f"BVH {bvh}")
    else:
        from meep_ik.gltf import load_gltf

        asset = load_gltf(gltf)
        if not asset.clips:
            raise ValueError(f"{gltf}: no animation to play")
        c = asset.clips[0]
        sk, lp, lr, rate, label = asset.skeleton, c.local_positions, c.local_rotations, c.fps, \
            f"glTF {gltf}"
        _leg_length(sk, gltf)
    step = max(1, round(rate / fps)) if rate > 0 else 1
    lp, lr = lp[::step].copy(), lr[::step].copy()
    root = int(np.flatnonzero(sk.parents < 0)[0])
    travel = lp[:, root, [0, 2]].astype(np.float64)
    lp[:, root, [0, 2]] = 0.0
    return sk, lp, lr, travel, (rate / step if rate > 0 else fps), label


def _leg_length(sk, source):
    """Thigh + shin of the left leg (rest pose), or ValueError naming ``source``."""
    foot = sk.bone_by_type("foot-left")
    right = sk.bone_by_type("foot-right")
    if foot is None or right is None:
        raise ValueError(f"{source}: no legs found (no bones tagged foot-left / foot-right by "
                         "BoneMapping); a humanoid rig is needed")
    a, b, c = sk.chain(foot, 3)
    p = sk.rest_world()[0]
    return float(np.linalg.norm(p[b] - p[a]) + np.linalg.norm(p[c] - p[b]))


def adapted_walk(heights=None, spacing=0.5, characters=24, frames=240, out=print, *,
                 terrain=None, motion=None, outdir=None, seed=7, progress=None):
    """The terrain adaptation: ``characters`` playing ``motion`` (``load_motion``'s tuple;
    default the procedural walk) over ``terrain`` (default: the height grid ``heights``);
    the contact figures of the clip as it is, of Meep's 2BIK + 1BSA recipe and of the
    adapted frame (``Adaptation()``).  With ``outdir``, writes ``frame.png``, ``crowd.gif``
    and ``crowd.glb`` there (pictures need matplotlib).  Returns the three
    :class:`~meep_ik.adaptation.ContactQuality`."""
    from meep_ik import Adaptation, Terrain
    from meep_ik.adaptation import contact_quality

    if terrain is None:
        terrain = Terrain.from_heightfield(heights, spacing=spacing)
    sk, lp, lr, travel, fps, label = motion if motion is not None else load_motion()
    frames = min(frames, len(lp) - 1)
    base = terrain.bounds[0, [0, 2]]
    size = terrain.bounds[1, [0, 2]] - base
    reach = float(np.abs(travel).max()) + 2.0
    if np.any(size <= 2 * reach):
        raise ValueError(f"terrain: {size.tolist()} m is too small for this clip's travel of "
                         f"{reach - 2.0:.1f} m each way")
    extent = (base + reach, base + size - reach)
    ankle = float(sk.rest_world()[0][sk.bone_by_type("foot-left"), 1])
    out(f"terrain adaptation: {characters} characters playing {label} ({frames} frames at "
        f"{fps:.0f} fps) over the ground")
    figures, kept = [], None
    for label_, ad, opts in (("clip as it is (no IK)", Adaptation.off(),
                              dict(two_bone=False, one_bone=False)),
                             ("Meep's 2BIK + 1BSA", None, dict(offset=ankle)),
                             ("adapted (Adaptation())", Adaptation(),
                              dict(keep=outdir is not None, progress=progress))):
        if ad is not None and ad.hips:
            out("  (the adapted frame's kernels load now; the first run after an install "
                "compiles them, ~20 s)")
        r = play_on_terrain(sk, lp, lr, travel, terrain, characters, frames, ad, fps,
                            (extent[0], extent[1]), seed=seed, **opts)
        src, res, floors, dt = r[:4]
        q = contact_quality(terrain, src, res, floors, 1 / fps)
        out(f"  {label_:<24s} {q}")
        figures.append(q)
        if len(r) > 4:
            kept = r[4]
    out(f"  adapted frame: {dt * 1e3:.2f} ms for the {characters} characters")
    if outdir is not None:
        _write_outputs(outdir, terrain, sk, kept, fps, out)
    return figures


def _write_outputs(outdir, terrain, sk, kept, fps, out):
    """``frame.png``, ``crowd.gif`` (pictures of a few characters) and ``crowd.glb`` (the
    baked crowd and its ground) into ``outdir``."""
    import os

    os.makedirs(outdir, exist_ok=True)
    feet = [sk.bone_by_type("foot-left"), sk.bone_by_type("foot-right")]
    show = slice(0, 1)                   # one character, close up
    F = len(kept["lp"])

    def world(p, r, f):
        wp, _ = sk.forward_kinematics(p[f, show], r[f, show], kept["root_p"][f, show],
                                      kept["root_r"][f, show], dtype=np.float64)
        return wp
    written = []
    try:
        from meep_ik import render
        mid = F // 2
        png = os.path.join(outdir, "frame.png")
        render.frame_png(png, terrain, sk, world(kept["lp"], kept["lr"], mid),
                         world(kept["out_p"], kept["out_r"], mid), feet,
                         title=f"frame {mid}: animation (grey) and IK (blue)")
        written.append(png)
        gif = os.path.join(outdir, "crowd.gif")
        picks = range(0, min(F, int(3 * fps)), max(1, int(fps // 15)))
        before = np.array([world(kept["lp"], kept["lr"], f) for f in picks])
        after = np.array([world(kept["out_p"], kept["out_r"], f) for f in picks])
        render.animation_gif(gif, terrain, sk, before[:, :1], after[:, :1], feet,
                             fps / max(1, int(fps // 15)), title="terrain adaptation")
        written.append(gif)
    except ImportError as e:
        out(f"  pictures skipped: {e}")
    try:
        from meep_ik.gltf import save_gltf, stick_figure
        glb = os.path.join(outdir, "crowd.glb")
        save_gltf(glb, sk, kept["out_p"], kept["out_r"], fps, root_positions=kept["root_p"],
                  root_rotations=kept["root_r"], terrain=terrain, meshes=[stick_figure(sk)])
        written.append(glb)
    except ImportError as e:
        out(f"  .glb skipped: {e}")
    for w in written:
        out(f"  wrote {w}")


def procedural_heights(nx=240, nz=240, spacing=0.5):
    """Rolling hills, float32 (nx, nz): slopes up to ~20 degrees, no data needed."""
    x = np.arange(nx)[:, None] * spacing
    z = np.arange(nz)[None, :] * spacing
    h = 1.6 * np.sin(0.21 * x) * np.cos(0.17 * z) + 0.8 * np.sin(0.05 * x + 0.09 * z)
    return h.astype(np.float32)


def legs_ok(err, tilt, n_legs, limb=0.9):
    """The checks of a ``legs_on_terrain`` frame: at least 30% of the legs reach their contact
    (the rest hover or cannot reach), every reaching ankle on its contact within 1e-4 of the
    limb, every placed foot within 1e-4 rad of the ground normal."""
    return (len(err) >= 0.3 * n_legs and float(err.max()) < 1e-4 * limb
            and float(tilt.max()) < np.degrees(1e-4))


def _parser():
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m meep_ik",
        description="meep_ik's main job: the solvers checked by forward kinematics on an "
                    "embedded scene, then a crowd playing a clip over terrain with the "
                    "terrain adaptation, its contact figures before and after IK, a PNG, "
                    "an animated GIF and a .glb of the baked crowd.")
    p.add_argument("--out", default="meep_ik_out", metavar="DIR",
                   help="folder for frame.png, crowd.gif, crowd.glb (default: %(default)s)")
    p.add_argument("--characters", type=int, default=24, metavar="N",
                   help="characters in the crowd (default: %(default)s)")
    p.add_argument("--frames", type=int, default=240, metavar="N",
                   help="frames played, at about 60 fps (default: %(default)s)")
    p.add_argument("--bvh", metavar="FILE", help="motion from a BVH file (a humanoid rig)")
    p.add_argument("--gltf", metavar="FILE", help="motion from a glTF / GLB file (its first "
                   "animation; needs pygltflib)")
    p.add_argument("--scale", type=float, metavar="M",
                   help="metres per BVH unit (default: guessed from the legs)")
    p.add_argument("--dem", action="store_true",
                   help="the real elevation model (matplotlib's Jacksboro DEM at 0.5 m cells) "
                        "instead of the procedural hills")
    p.add_argument("--seed", type=int, default=7, help="random seed of the crowd's starts, "
                   "headings and places (default: %(default)s)")
    p.add_argument("--no-files", action="store_true", help="write nothing, print only")
    return p


def _progress(total, out):
    """A progress callback for ``total`` frames: tqdm's bar when tqdm is installed."""
    try:
        from tqdm import tqdm
    except ImportError:
        def tick(f):
            if f == 0 or (f + 1) % max(1, total // 4) == 0:
                out(f"  frame {f + 1} of {total}")
        return tick, lambda: None
    bar = []                          # made at the first frame: the bar shows that run only

    def tick(f):
        if not bar:
            bar.append(tqdm(total=total, desc="  adapted crowd", unit="frame", leave=False))
        bar[0].update(1)
    return tick, (lambda: bar and bar[0].close())


def main(argv=None, out=print):
    """The main job (``python -m meep_ik --help``).  Returns 0, 1 when a check by forward
    kinematics fails (and says which), 2 for a bad argument or input file (a one-line
    error on stderr)."""
    import sys

    args = _parser().parse_args(argv)          # None: sys.argv (the console script)
    if args.characters < 1 or args.frames < 2:
        print("meep_ik: error: --characters must be >= 1 and --frames >= 2", file=sys.stderr)
        return 2
    try:
        motion = load_motion(args.bvh, args.gltf, args.scale)
        terrain = None
        if args.dem:
            from matplotlib import cbook

            from meep_ik import Terrain
            dem = cbook.get_sample_data("jacksboro_fault_dem.npz")["elevation"].astype(np.float32)
            terrain = Terrain.from_heightfield((dem - dem.min()) * np.float32(0.5 / 74.5),
                                               spacing=0.5)
    except (OSError, ValueError, ImportError) as e:
        print(f"meep_ik: error: {e}", file=sys.stderr)
        return 2
    out("loading the kernels (the first run after an install compiles them, a few minutes; "
        "numba caches them on disk for the next runs)")
    checks = {"FABRIK arm": _arm_demo(out), "FABRIK crowd": _crowd_demo(out)}
    err, tilt, _, _ = legs_on_terrain(procedural_heights(), 0.5, 1000, out)
    checks["feet on procedural ground"] = legs_ok(err, tilt, 2000)
    err, written = ecs_crowd(procedural_heights(120, 120), 0.5, 200, out)
    checks["ECS crowd"] = (written >= 0.9 * 400 and len(err) >= 0.3 * 400
                           and float(err.max()) < 1e-4 * 0.9)
    tick, done = _progress(min(args.frames, len(motion[1]) - 1), out)
    try:
        _, _, adapted = adapted_walk(procedural_heights(), 0.5, args.characters, args.frames,
                                     out, terrain=terrain, motion=motion, seed=args.seed,
                                     outdir=None if args.no_files else args.out,
                                     progress=tick)
    except ValueError as e:
        done()
        print(f"meep_ik: error: {e}", file=sys.stderr)
        return 2
    done()
    checks["terrain adaptation"] = (adapted.sole_p95 < 0.01 and adapted.placed >= 0.99
                                    and adapted.slide <= adapted.source_slide + 1e-4)
    failed = [k for k, ok in checks.items() if not ok]
    for k in failed:
        out(f"CHECK FAILED: {k}")
    return 1 if failed else 0
