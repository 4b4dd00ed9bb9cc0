"""Figures 5 and 7: synthetic reconstructions at three resolutions, and the ambient-light sweep.

The paper's synthetic setup (§5.1): a 0.05 m card at (0.52, 0.57, 0.30) m, the D11 scene plane and
FOV, a 100 x 100 ground truth rendered with 8 x 8 sources per pixel onto a 1008^2 wall, area-binned
to 126^2, 45 dB. The occluder is known here (localization is Table 1's experiment). Reconstructions
at 50^2, 40^2, 25^2 (6 x 6 sources per patch, as published, A from ``transport_operator``) by TV-FISTA on the
differenced photo (eq. 11), least squares and Tikhonov, each at its best lambda against the ground
truth (TV: quarter-decade grid 1e-4 .. 10^-2.5; Tikhonov: ``pipeline.TIKHONOV_GRID``; an oracle
choice, as in the paper's comparison), PSNR and SSIM against the ground truth area-averaged to
each resolution; and how much one common TV lambda loses at each resolution. Then ambient light at
SBR = 1 and 0.5 (``simulate_photo``'s random lamps; the same camera, so the same read noise, 45 dB
of the signal) at 50^2, by differencing alone (``background`` 0) and with a degree-2 smooth
nuisance (``background`` 2), TV lambda fixed at the no-ambient best and at each case's best.

    python experiments/fig5_fig7_reconstruction.py [--quick]

Writes ``results/fig5_fig7.json``, ``results/fig5.png`` and ``results/fig7.png``.
"""

from __future__ import annotations

import argparse
import os
import time

import torch
from _common import RESULTS, machine, print_table, write_json

from torchperiscope.geometry import Geometry, ScenePlane, Wall, area_resample
from torchperiscope.metrics import compare
from torchperiscope.occluders import card
from torchperiscope.pipeline import TIKHONOV_GRID
from torchperiscope.plotting import figure_reconstruction
from torchperiscope.simulate import builtin_scene, simulate_photo
from torchperiscope.solvers import NormalEquations, select_lambda, tv_fista
from torchperiscope.transport import transport_operator

SCENE = dict(x=(0.021, 0.429), z=(0.136, 0.4445))
WALL = dict(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852))
POSE = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)
LAMS = [10.0 ** (e / 4) for e in range(-16, -9)]  # 1e-4 .. 10^-2.5, quarter decades


def geometry(scene_res, wall_res=(126, 126)) -> Geometry:
    return Geometry(ScenePlane(resolution=scene_res, **SCENE), Wall(resolution=wall_res, **WALL))


def photos(gt, quick: bool) -> dict:
    fine = (504, 504) if quick else (1008, 1008)
    out = {}
    for sbr in (None, 1.0, 0.5):
        sim = simulate_photo(
            gt,
            geometry((100, 100)),
            card(0.05),
            POSE,
            photo_resolution=fine,
            quadrature=4 if quick else 8,
            snr_db=45,
            sbr=sbr,
            generator=torch.Generator().manual_seed(0),
        )
        out[sbr] = sim.photo.float()
    return out


def reconstruct(y, res, gt, q=6, lams=None, background=0):
    """TV-FISTA at each ``lam`` of ``lams`` (best against the truth kept), least squares, Tikhonov
    at its best ``lam`` on ``TIKHONOV_GRID``; all on the same differenced photo (eq. 11) with the
    same ``background`` nuisance."""
    g = geometry(res)
    t = time.perf_counter()
    op = transport_operator(g, card(0.05), POSE.float(), quadrature=q)  # compressed Kronecker sum
    t_op = time.perf_counter() - t
    truth = area_resample(gt, res).float()
    rows, sweep = {}, {}
    t = time.perf_counter()
    best = None
    for lm in lams or LAMS:
        f, hist = tv_fista(op, y, lm, max_iter=400, tol=1e-5, background=background)
        m = compare(f, truth)
        sweep[f"{lm:.3g}"] = {"psnr": m["psnr"], "ssim": m["ssim"], "iterations": hist.n_iter}
        if best is None or m["psnr"] > best[1]["psnr"]:
            best = (lm, m, f, hist.n_iter)
    t_tv = time.perf_counter() - t
    rows["tv"] = {**best[1], "lam": best[0], "iterations": best[3], "sweep": sweep}
    t = time.perf_counter()
    normal = NormalEquations(op, y, background=background)  # one float64 Gram + eigh for LS and the grid
    ls = normal(0.0)
    rows["least_squares"] = compare(ls, truth)
    lam_t, tk, mse = select_lambda(normal, truth, TIKHONOV_GRID)
    rows["tikhonov"] = {
        **compare(tk, truth),
        "lam": lam_t,
        "at_grid_edge": lam_t in (TIKHONOV_GRID[0], TIKHONOV_GRID[-1]),
    }
    rows["seconds"] = {"operator": t_op, "tv_sweep": t_tv, "baselines": time.perf_counter() - t}
    return rows, {
        "ground truth": truth[0],
        "TV-FISTA": best[2][0],
        "least squares": ls[0].float(),
        "Tikhonov": tk[0].float(),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="504^2 wall and 4 x 4 sources for the simulation")
    args = ap.parse_args()
    gt = builtin_scene("shapes", (100, 100))[None]
    ys = photos(gt, args.quick)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_start = time.perf_counter()
    table, results = [], {"machine": machine(), "loadavg_before": os.getloadavg(), "fig5": {}, "fig7": {}}
    figs = []
    for res in ((50, 50), (40, 40), (25, 25)):
        rows, imgs = reconstruct(ys[None], res, gt)  # ys[None]: the photo without ambient light
        results["fig5"][f"{res[0]}x{res[1]}"] = rows
        tv, ls, tk = rows["tv"], rows["least_squares"], rows["tikhonov"]
        table.append(
            {
                "N": f"{res[0]}x{res[1]}",
                "TV_psnr": tv["psnr"],
                "TV_ssim": tv["ssim"],
                "LS_psnr": ls["psnr"],
                "LS_ssim": ls["ssim"],
                "Tik_psnr": tk["psnr"],
                "Tik_ssim": tk["ssim"],
                "TV_gain_dB": tv["psnr"] - max(ls["psnr"], tk["psnr"]),
                "TV_lam": tv["lam"],
                "Tik_lam": tk["lam"],
            }
        )
        figs.append((res, imgs))
        print(f"{res}: {rows['seconds']}", flush=True)
    print(f"machine: {machine()}\nFigure 5 (known occluder, 45 dB):")
    print_table(table, list(table[0]), {k: ".3g" if "lam" in k else ".2f" for k in table[0] if k != "N"})

    # one normalized lambda for every resolution: the PSNR lost against each resolution's best
    common = []
    for key in results["fig5"]["50x50"]["tv"]["sweep"]:
        row = {"lam": float(key)}
        for N, rows in results["fig5"].items():
            sw = rows["tv"]["sweep"]
            row[f"loss_{N}"] = max(v["psnr"] for v in sw.values()) - sw[key]["psnr"]
        row["worst_loss_dB"] = max(v for k, v in row.items() if k.startswith("loss_"))
        common.append(row)
    results["common_lambda"] = common
    print("\nOne TV lambda at every resolution (PSNR lost against each resolution's best):")
    print_table(common, list(common[0]), {k: ".3g" if k == "lam" else ".2f" for k in common[0]})

    amb = []
    lam50 = results["fig5"]["50x50"]["tv"]["lam"]
    for bg in (0, 2):
        for sbr in (None, 1.0, 0.5):
            rows, imgs = reconstruct(ys[sbr], (50, 50), gt, background=bg)
            results["fig7"][f"background{bg}_sbr{sbr}"] = rows
            sweep = rows["tv"]["sweep"]
            amb.append(
                {
                    "background": bg,
                    "SBR": "inf" if sbr is None else f"{sbr:g}",
                    "TV_psnr": sweep[f"{lam50:.3g}"]["psnr"],
                    "TV_ssim": sweep[f"{lam50:.3g}"]["ssim"],
                    "TV_best_psnr": rows["tv"]["psnr"],
                    "TV_best_lam": rows["tv"]["lam"],
                    "Tik_psnr": rows["tikhonov"]["psnr"],
                    "imgs": imgs,
                }
            )
    dark = amb[0]["TV_psnr"]  # differencing alone, no ambient light: the reference
    for a in amb:
        a["loss_dB"] = dark - a["TV_psnr"]
        a["loss_best_dB"] = amb[0]["TV_best_psnr"] - a["TV_best_psnr"]
    print(f"\nFigure 7 (ambient light, 50x50, TV lam {lam50:.3g} = the no-ambient best; losses against "
          "differencing alone without ambient light):")
    cols = ["background", "SBR", "TV_psnr", "TV_ssim", "loss_dB", "TV_best_psnr", "TV_best_lam",
            "loss_best_dB", "Tik_psnr"]
    print_table(amb, cols, {c: ".3f" if c == "TV_ssim" else ".3g" if "lam" in c else ".2f" for c in cols[2:]})
    results["seconds_total"] = time.perf_counter() - t_start
    results["loadavg_after"] = os.getloadavg()
    results["fig7_table"] = [{k: v for k, v in a.items() if k != "imgs"} for a in amb]
    results["fig5_table"] = table
    write_json("fig5_fig7.json", results)

    fig, axes = plt.subplots(len(figs), 4, figsize=(14, 3.4 * len(figs)))
    from torchperiscope.plotting import show_scene

    for row, (res, imgs) in zip(axes, figs, strict=True):
        for ax, (title, img) in zip(row, imgs.items(), strict=True):
            show_scene(ax, img, geometry(res), f"{title} ({res[0]}x{res[1]})", scale=float(gt.max()))
    fig.tight_layout()
    fig.savefig(RESULTS / "fig5.png", dpi=100)
    f7 = figure_reconstruction(
        {f"SBR {a['SBR']}, background {a['background']}": a["imgs"]["TV-FISTA"] for a in amb},
        geometry((50, 50)),
    )
    f7.savefig(RESULTS / "fig7.png", dpi=100)
    print(f"wrote {RESULTS / 'fig5_fig7.json'}, fig5.png, fig7.png")


if __name__ == "__main__":
    main()
