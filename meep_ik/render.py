"""Pictures of characters on terrain (matplotlib, no pyplot state): a PNG of one frame and an
animated GIF, the ground shaded and each skeleton drawn as the animation had it (grey) and
as IK left it (blue), feet before (grey crosses) and after (red dots).

``pip install 'meep_ik[demo]'`` brings matplotlib (and Pillow, which it uses for GIFs).
"""
from __future__ import annotations

import numpy as np

__all__ = ["frame_png", "animation_gif"]


def _figure():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError("meep_ik.render needs matplotlib: pip install 'meep_ik[demo]'") from None
    fig = Figure(figsize=(8, 6), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _patch(terrain, centre, half):
    """Ground heights on a grid of 48 x 48 points around ``centre`` (x, z), ``half`` metres
    either way, by vertical raycasts."""
    xs = np.linspace(centre[0] - half, centre[0] + half, 48)
    zs = np.linspace(centre[1] - half, centre[1] + half, 48)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    o = np.c_[X.ravel(), np.full(X.size, 1e4), Z.ravel()]
    hits = terrain.raycast(o, np.tile([0.0, -1.0, 0.0], (X.size, 1)))
    Y = np.where(hits.hit, hits.point[:, 1], np.nan).reshape(X.shape)
    return X, Y, Z


def _draw(ax, terrain, parents, before, after, feet, centre, half, title):
    """One frame: ground patch, skeletons (world positions (m, n, 3)), feet."""
    from matplotlib.colors import LightSource

    X, Y, Z = _patch(terrain, centre, half)
    filled = np.where(np.isnan(Y), np.nanmin(Y) if np.isfinite(Y).any() else 0.0, Y)
    shade = LightSource(azdeg=315, altdeg=45).shade(filled, cmap=_terrain_cmap(), vert_exag=1.0,
                                                   blend_mode="soft")
    # matplotlib's 3D axes are z-up: plot (x, z, y)
    ax.plot_surface(X, Z, filled, facecolors=shade, rstride=1, cstride=1, linewidth=0,
                    antialiased=False, shade=False, zorder=1)
    for pts, colour, width, style in ((before, "0.45", 1.0, "--"), (after, "tab:blue", 1.8, "-")):
        for sk in pts:
            for b, p in enumerate(parents):
                if p >= 0:
                    ax.plot([sk[p, 0], sk[b, 0]], [sk[p, 2], sk[b, 2]], [sk[p, 1], sk[b, 1]],
                            color=colour, lw=width, ls=style, zorder=3)
    fb, fa = before[:, feet].reshape(-1, 3), after[:, feet].reshape(-1, 3)
    ax.scatter(fb[:, 0], fb[:, 2], fb[:, 1], color="0.2", marker="x", s=30, zorder=4)
    ax.scatter(fa[:, 0], fa[:, 2], fa[:, 1], color="tab:red", s=24, zorder=5)
    lo = float(np.nanmin(after[..., 1])) - 0.3
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(lo, lo + 2 * half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_zlabel("y (m)")
    ax.set_title(title, fontsize=10)
    ax.view_init(elev=12, azim=-70)


def _terrain_cmap():
    from matplotlib import colormaps
    return colormaps["terrain"]


def frame_png(path, terrain, skeleton, before, after, feet, title="meep_ik"):
    """Write a PNG of one frame: ``before`` / ``after`` (m, n, 3) world bone positions of the
    characters to draw (the animation, the IK output), ``feet`` their foot bone indices."""
    fig = _figure()
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    centre, half = _view(before, after)
    _draw(ax, terrain, skeleton.parents, before, after, feet, centre, half, title)
    fig.savefig(path)


def _view(before, after):
    pts = np.concatenate([before.reshape(-1, 3), after.reshape(-1, 3)])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[2] + hi[2]))
    half = max(1.2, 0.6 * max(hi[0] - lo[0], hi[2] - lo[2]))
    return centre, half


def animation_gif(path, terrain, skeleton, before, after, feet, fps, title="meep_ik"):
    """Write an animated GIF: ``before`` / ``after`` (F, m, n, 3) world bone positions per
    frame, played at ``fps``; the view follows the characters."""
    from PIL import Image

    frames = []
    for f in range(len(before)):
        fig = _figure()
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
        centre, half = _view(before[f], after[f])
        _draw(ax, terrain, skeleton.parents, before[f], after[f], feet, centre, half,
              f"{title}  t = {f / fps:.2f} s")
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3]).convert("P", palette=Image.ADAPTIVE))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps),
                   loop=0)
