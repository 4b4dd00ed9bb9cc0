"""Cramér–Rao bound maps with and without the occluder, and the CFOV (paper Figs. 3-4).

D11 wall (FOV x in [0.521, 0.9582], z in [0.048, 0.4852], D = 1.03) at 63 x 63 pixels (the
published localization binning; ``--wall 126`` for the reconstruction one, several times slower),
the card on its bar at the measured pose (0.475, 0.570, 0.214), scene resolutions N = 10^2, 20^2,
30^2, Lambertian emitter, noise sigma = 1 (in the units of ``A f``; A from ``transport_matrix``
has m^2 patch weights, so only ratios between maps are comparable with the paper's figures).

The hidden plane is widened beyond the monitor (default x in [-0.4, 1.0], z in [0, 1.0]): the
monitor rectangle itself lies entirely inside this occluder's CFOV, which the script also reports
("monitor" rows), so it would show no boundary.

CRB entries that float64 cannot resolve (pixels with weight in A's numerical null space: outside
the CFOV, and everywhere without the occluder) are shown and summarized by their lower bound
``variance_floor``; see :func:`torchperiscope.analysis.crb`.

Run: ``python experiments/crb_maps.py [--quick] [--out experiments/results]``; writes
``crb_maps.json`` and ``crb_maps.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from torchperiscope.analysis import cfov_mask, crb, crb_map, scene_extent
from torchperiscope.geometry import Geometry, ScenePlane, Wall
from torchperiscope.occluders import card_with_bar
from torchperiscope.transport import transport_matrix

FOV = dict(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852))
MONITOR = dict(x=(0.021, 0.429), z=(0.136, 0.4445))
POSE = (0.475, 0.570, 0.214)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parent / "results", help="output folder"
    )
    p.add_argument("--quick", action="store_true", help="N = 10^2 only")
    p.add_argument(
        "--wall", type=int, default=63, help="wall pixels per side (default 63: < 1 min on 2 cores)"
    )
    p.add_argument("--resolutions", type=int, nargs="+", default=[10, 20, 30], help="scene pixels per side")
    p.add_argument("--quadrature", type=int, default=4, help="sources per patch and axis")
    p.add_argument("--scene-x", type=float, nargs=2, default=[-0.4, 1.0], metavar=("X0", "X1"))
    p.add_argument("--scene-z", type=float, nargs=2, default=[0.0, 1.0], metavar=("Z0", "Z1"))
    p.add_argument("--sigma", type=float, default=1.0, help="noise standard deviation")
    args = p.parse_args(argv)
    if args.quick:
        args.resolutions = [10]
    return args


def _num(v: float):
    """JSON-safe float: non-finite -> None."""
    return float(v) if math.isfinite(v) else None


def run(args) -> dict:
    occ = card_with_bar(0.075)
    pose = torch.tensor([POSE], dtype=torch.float64)
    wall = Wall(resolution=(args.wall, args.wall), **FOV)
    rows, maps = [], []
    for n in args.resolutions:
        t0 = time.perf_counter()
        g = Geometry(ScenePlane(x=tuple(args.scene_x), z=tuple(args.scene_z), resolution=(n, n)), wall)
        m = crb_map(g, occ, pose, quadrature=args.quadrature, sigma=args.sigma)
        s = m.summary()[0]
        gm = Geometry(
            ScenePlane(resolution=(n, n), **MONITOR), wall
        )  # occluded only: the free map is the same story
        res_m = crb(
            transport_matrix(gm, occ, pose, quadrature=args.quadrature, dtype=torch.float64), args.sigma
        )
        cfov_m = cfov_mask(gm, occ, pose)
        elapsed = time.perf_counter() - t0
        rows.append(
            {
                "N": n * n,
                "side": n,
                "wall": args.wall,
                "seconds": round(elapsed, 2),
                "n_in": s["n_in"],
                "n_out": s["n_out"],
                "occluded_median_in": _num(s["occluded_median_in"]),
                "occluded_median_out": _num(s["occluded_median_out"]),
                "unoccluded_median_in": _num(s["unoccluded_median_in"]),
                "unoccluded_median_out": _num(s["unoccluded_median_out"]),
                "ratio_out_in_occluded": _num(s["occluded_median_out"] / s["occluded_median_in"]),
                "ratio_unoccluded_over_occluded_in": _num(
                    s["unoccluded_median_in"] / s["occluded_median_in"]
                ),
                "estimable_fraction_in": s["occluded_estimable_in"],
                "estimable_fraction_out": s["occluded_estimable_out"],
                "estimable_fraction_unoccluded": float(m.result_free.estimable.double().mean()),
                "rank_occluded": int(m.result.rank[0]),
                "rank_unoccluded": int(m.result_free.rank[0]),
                "log10_condition_occluded": _num(math.log10(float(m.result.condition[0]))),
                "log10_condition_unoccluded": _num(math.log10(float(m.result_free.condition[0]))),
                "monitor_cfov_fraction": float(cfov_m.mean()),
                "monitor_occluded_median": _num(float(res_m.variance_floor.median())),
                "monitor_estimable_fraction": float(res_m.estimable.double().mean()),
            }
        )
        maps.append((g, m))
        print(f"N = {n}^2 done in {elapsed:.1f} s", flush=True)
    return {"rows": rows, "maps": maps}


def print_table(rows):
    head = (
        f"{'N':>6} {'in':>4} {'out':>4} {'CRB in':>10} {'CRB out':>10} {'out/in':>9} "
        f"{'free in':>10} {'free out':>10} {'rank occ':>8} {'rank free':>9} {'monitor':>10}"
    )
    print(head)
    print("-" * len(head))

    def f(v):
        return f"{v:10.3g}" if v is not None else f"{'inf':>10}"

    for r in rows:
        print(
            f"{r['N']:>6} {r['n_in']:>4} {r['n_out']:>4} "
            f"{f(r['occluded_median_in'])} {f(r['occluded_median_out'])} {r['ratio_out_in_occluded']:9.2g} "
            f"{f(r['unoccluded_median_in'])} {f(r['unoccluded_median_out'])} "
            f"{r['rank_occluded']:>8} {r['rank_unoccluded']:>9} {f(r['monitor_occluded_median'])}"
        )
    print(
        "medians of the per-pixel CRB (sigma = 1); 'out' and 'free' entries are not estimable in float64 and"
    )
    print(
        "are lower bounds (variance_floor); 'monitor' = median over the D11 monitor plane "
        "(all of it inside the CFOV)."
    )


def plot(maps, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    from torchperiscope.analysis import plot_cfov

    fig, axes = plt.subplots(
        2, len(maps), figsize=(4.2 * len(maps), 7.4), squeeze=False, constrained_layout=True
    )
    for j, (g, m) in enumerate(maps):
        imgs = [
            m.result_free.image(g.scene.resolution, "variance_floor")[0],
            m.result.image(g.scene.resolution, "variance_floor")[0],
        ]
        finite = torch.cat([i[torch.isfinite(i)] for i in imgs])
        norm = LogNorm(vmin=float(finite.min()), vmax=float(finite.max()))
        n = g.scene.resolution[0]
        for i, (img, title) in enumerate(zip(imgs, ("No occluder", "Occluder present"), strict=True)):
            ax = axes[i, j]
            im = ax.imshow(
                img.numpy(), extent=scene_extent(g), norm=norm, cmap="viridis", interpolation="nearest"
            )
            plot_cfov(ax, g, m.polygon[0])
            (mx0, mx1), (mz0, mz1) = MONITOR["x"], MONITOR["z"]
            ax.plot(
                [mx0, mx1, mx1, mx0, mx0],
                [mz0, mz0, mz1, mz1, mz0],
                color="white",
                linestyle=":",
                linewidth=1,
            )
            ax.set_title(f"{title}, N = {n}x{n}")
            ax.set_xlabel("x (m)")
            ax.set_ylabel("z (m)")
        fig.colorbar(im, ax=axes[:, j], shrink=0.8, label="CRB, sigma = 1 (log scale)")
    fig.suptitle(
        "Cramér–Rao bound per scene pixel, D11 card + bar at (0.475, 0.570, 0.214), wall "
        f"{g.wall.resolution[0]}x{g.wall.resolution[1]}\nred dashed: CFOV boundary; white dotted: the D11 "
        "monitor; pixels not estimable in float64 shown at their lower bound"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    res = run(args)
    print_table(res["rows"])
    plot(res["maps"], args.out / "crb_maps.png")
    out = {
        "description": "CRB maps with/without the D11 occluder (paper Figs. 3-4); medians of the "
        "per-pixel bound inside/outside the CFOV (cfov_mask > 0.5); non-estimable entries are lower bounds",
        "config": {
            "wall": args.wall,
            "resolutions": args.resolutions,
            "quadrature": args.quadrature,
            "scene_x": args.scene_x,
            "scene_z": args.scene_z,
            "sigma": args.sigma,
            "pose": POSE,
            "fov": FOV,
            "monitor": MONITOR,
            "occluder": "card_with_bar(0.075)",
            "quick": args.quick,
        },
        "polygon_xz": np.round(res["maps"][0][1].polygon[0], 6).tolist(),
        "rows": res["rows"],
        "seconds_total": round(time.perf_counter() - t0, 2),
        "threads": torch.get_num_threads(),
    }
    (args.out / "crb_maps.json").write_text(json.dumps(out, indent=2, allow_nan=False))
    print(f"wrote {args.out / 'crb_maps.json'} and {args.out / 'crb_maps.png'} ({out['seconds_total']} s)")
    return out


if __name__ == "__main__":
    main()
