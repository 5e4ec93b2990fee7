"""The default lake: a synthetic Claytor-Lake-like dammed valley and the mission geometry that
fits it (the terrain of `generate_claytor(seed=690)`).

    python -m sim.claytor --out configs/claytor_terrain.npz [--seed N] [--plot PNG]

writes the terrain file (DESIGN §3.5) and prints a short description.

Geometry of the default mission (metres, NED, (north, east)):
- AREA: a 780 m (across the channel) × 500 m (along it) rectangle over the straight reach
  of the valley near the origin, rotated with the valley (axis heading 20°). The deep channel
  runs through its middle and the true 15 m isobath crosses it on both banks (≈ 550-700 m
  of it on each side); every point of its boundary has at least ~3.5 m of water.
- PRIOR_LINE: the prior's deepest line (DESIGN §4.3, depth_max 25, width 300): it follows
  the channel only roughly — offset 40 m to the east bank and rotated 10° — so the prior's
  15 m isobath (≈190 m either side of it) is near the true one but visibly off.
- START: [north, east, heading_deg] inside the area 60 m from its western (bank) edge,
  heading across the channel.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence

import numpy as np

from sim.terrain import Terrain, generate_claytor

SEED = 690
LEVEL = 15.0
PRIOR_DEPTH_MAX = 25.0
PRIOR_WIDTH = 300.0
VALLEY_AXIS_DEG = 20.0

AREA: list[list[float]] = [[-42.0, -441.0], [428.0, -270.0], [161.0, 463.0], [-309.0, 292.0]]
PRIOR_LINE: list[list[float]] = [[-910.0, -492.0], [995.0, 608.0]]
START: list[float] = [-6.0, -364.0, 110.0]


def prior_mean(points: np.ndarray, line: Sequence[Sequence[float]] = PRIOR_LINE,
               depth_max: float = PRIOR_DEPTH_MAX, width: float = PRIOR_WIDTH) -> np.ndarray:
    """Paper prior m(p) = max(depth_max (1 - (d(p, line)/width)^2), 0) at points (n, 2) -> (n,)
    metres (for plots and descriptions; the mapping service owns its own copy)."""
    p = np.asarray(points, dtype=float)
    a = np.asarray(line[0], dtype=float)
    b = np.asarray(line[1], dtype=float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
    return np.maximum(depth_max * (1.0 - (d / width) ** 2), 0.0)


def points_in_polygon(points: np.ndarray, polygon: Sequence[Sequence[float]]) -> np.ndarray:
    """Even-odd point-in-polygon test: points (n, 2), polygon [[n, e], ...] -> (n,) bool."""
    p = np.asarray(points, dtype=float)
    poly = np.asarray(polygon, dtype=float)
    x, y = p[:, 1], p[:, 0]
    inside = np.zeros(p.shape[0], dtype=bool)
    m = poly.shape[0]
    for i in range(m):
        y1, x1 = poly[i]
        y2, x2 = poly[(i + 1) % m]
        cond = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (x < xc)
    return inside


def isobath_in_area(terrain: Terrain, level: float = LEVEL,
                    polygon: Sequence[Sequence[float]] = AREA
                    ) -> list[np.ndarray]:
    """Pieces of the `level` contour of the terrain that lie inside the polygon, each an
    (m, 2) array of (north, east) vertices."""
    import contourpy

    d = np.where(np.isfinite(terrain.depth), terrain.depth, -10.0)
    gen = contourpy.contour_generator(terrain.east, terrain.north, d)
    pieces: list[np.ndarray] = []
    for line in gen.lines(level):
        ne = np.asarray(line)[:, ::-1]  # contourpy gives (x=east, y=north)
        inside = points_in_polygon(ne, polygon)
        # split into runs of consecutive inside vertices
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            continue
        breaks = np.flatnonzero(np.diff(idx) > 1)
        for run in np.split(idx, breaks + 1):
            if run.size >= 2:
                pieces.append(ne[run])
    return pieces


def side_of_channel(points: np.ndarray, line: Sequence[Sequence[float]] = PRIOR_LINE
                    ) -> np.ndarray:
    """+1 for points east/right of the directed line, -1 for the other side: (n, 2) -> (n,)."""
    a = np.asarray(line[0], dtype=float)
    b = np.asarray(line[1], dtype=float)
    t = b - a
    right = np.array([-t[1], t[0]])
    return np.sign((np.asarray(points, dtype=float) - a) @ right)


def describe(terrain: Terrain) -> str:
    """A short human description of a terrain and the default mission geometry on it."""
    d = terrain.depth
    wet = np.isfinite(d) & (d > 0)
    sn, se = terrain.spacing
    n0, n1, e0, e1 = terrain.bounds
    pieces = isobath_in_area(terrain)
    length = {+1: 0.0, -1: 0.0}
    for piece in pieces:
        seg = np.linalg.norm(np.diff(piece, axis=0), axis=1)
        mids = 0.5 * (piece[1:] + piece[:-1])
        for s, L in zip(side_of_channel(mids), seg, strict=True):
            if s != 0:
                length[int(s)] += float(L)
    ring = np.asarray(AREA + [AREA[0]], dtype=float)
    edge = np.concatenate([np.linspace(ring[i], ring[i + 1], 200) for i in range(len(AREA))])
    bd = terrain.depth_at(edge)
    lines = [
        f"terrain: {d.shape[0]}x{d.shape[1]} nodes, spacing {sn:g} x {se:g} m, "
        f"north {n0:g}..{n1:g} m, east {e0:g}..{e1:g} m",
        f"depth: max {np.nanmax(d[wet]):.2f} m, wet {100 * wet.mean():.1f}% of the grid",
        f"area: {AREA} (min boundary depth {np.nanmin(bd):.1f} m)",
        f"prior line: {PRIOR_LINE} (depth_max {PRIOR_DEPTH_MAX:g}, width {PRIOR_WIDTH:g})",
        f"start: {START}",
        f"{LEVEL:g} m isobath inside the area: west bank {length[-1]:.0f} m, "
        f"east bank {length[+1]:.0f} m",
    ]
    return "\n".join(lines)


def plot(terrain: Terrain, path: str, title: str = "") -> None:
    """Depth map with the area, the true and prior 15 m isobaths, the prior line and start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = terrain.depth
    fig, ax = plt.subplots(figsize=(8, 9.5))
    wetd = np.where(np.isfinite(d) & (d > 0), d, np.nan)
    im = ax.pcolormesh(terrain.east, terrain.north, wetd, cmap="viridis_r", shading="auto")
    dry = (~(np.isfinite(d) & (d > 0))).astype(float)
    ax.contourf(terrain.east, terrain.north, dry, levels=[0.5, 1.5], colors=["#cdbf8f"])
    ax.contour(terrain.east, terrain.north, d, levels=[5, 10, 20, 25], colors="w",
               linewidths=0.4)
    ax.contour(terrain.east, terrain.north, d, levels=[LEVEL], colors="r", linewidths=1.3)
    gn, ge = np.meshgrid(terrain.north, terrain.east, indexing="ij")
    pm = prior_mean(np.stack([gn.ravel(), ge.ravel()], axis=1)).reshape(gn.shape)
    ax.contour(terrain.east, terrain.north, pm, levels=[LEVEL], colors="orange",
               linewidths=1.0, linestyles="--")
    a = np.asarray(AREA + [AREA[0]])
    ax.plot(a[:, 1], a[:, 0], "m-", lw=2, label="area")
    pl = np.asarray(PRIOR_LINE)
    ax.plot(pl[:, 1], pl[:, 0], "c--", lw=1.5, label="prior line")
    ax.plot(START[1], START[0], "k*", ms=13, label="start")
    h = math.radians(START[2])
    ax.arrow(START[1], START[0], 60 * math.sin(h), 60 * math.cos(h), width=6, color="k")
    ax.plot([], [], "r-", label=f"true {LEVEL:g} m isobath")
    ax.plot([], [], color="orange", ls="--", label=f"prior {LEVEL:g} m isobath")
    ax.set_xlim(terrain.east[0], terrain.east[-1])
    ax.set_ylim(terrain.north[0], terrain.north[-1])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or "synthetic Claytor Lake")
    ax.legend(loc="lower right", fontsize=8)
    fig.colorbar(im, ax=ax, label="depth (m)", shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim.claytor", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="configs/claytor_terrain.npz", help="terrain .npz to write")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--spacing", type=float, default=4.0, help="grid spacing (m)")
    ap.add_argument("--plot", default=None, help="also write a PNG of the lake")
    args = ap.parse_args(argv)
    terrain = generate_claytor(seed=args.seed, spacing=args.spacing)
    terrain.save(args.out)
    print(f"wrote {args.out} (seed {args.seed})")
    print(describe(terrain))
    if args.seed != SEED:
        print(f"note: AREA/PRIOR_LINE/START are tuned for seed {SEED}")
    if args.plot:
        plot(terrain, args.plot, title=f"synthetic Claytor Lake, seed {args.seed}")
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
