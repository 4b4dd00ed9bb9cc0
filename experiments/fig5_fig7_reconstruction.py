"""Figures 5 and 7: synthetic reconstructions at three resolutions, and the ambient-light sweep.

The paper's synthetic setup (§5.1): a 0.05 m card at (0.52, 0.57, 0.30) m, the D11 scene plane and
FOV, a 100 x 100 ground truth rendered with 8 x 8 sources per pixel onto a 1008^2 wall, area-binned
to 126^2, 45 dB. The occluder is known here (localization is Table 1's experiment). Reconstructions
at 50^2, 40^2, 25^2 by TV-FISTA on the differenced photo (eq. 11), least squares and Tikhonov (each
baseline at its best lambda against the truth), PSNR and SSIM against the ground truth area-averaged to
each resolution. Then ambient light at SBR = 1 and 0.5 (smooth, random low-order field), same noise.

    python experiments/fig5_fig7_reconstruction.py [--quick]

Writes ``results/fig5_fig7.json``, ``results/fig5.png`` and ``results/fig7.png``.
"""

from __future__ import annotations

import argparse
import time

import torch
from _common import RESULTS, machine, print_table, write_json

from torchperiscope.geometry import Geometry, ScenePlane, Wall, area_resample
from torchperiscope.metrics import compare
from torchperiscope.occluders import card
from torchperiscope.operators import Dense
from torchperiscope.pipeline import TIKHONOV_GRID
from torchperiscope.plotting import figure_reconstruction
from torchperiscope.simulate import builtin_scene, simulate_photo
from torchperiscope.solvers import least_squares, select_lambda, tikhonov, tv_fista
from torchperiscope.transport import transport_matrix

SCENE = dict(x=(0.021, 0.429), z=(0.136, 0.4445))
WALL = dict(depth=1.03, x=(0.521, 0.9582), z=(0.048, 0.4852))
POSE = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)
LAMS = [1e-3, 3e-3, 1e-2, 3e-2]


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


def reconstruct(y, res, gt, q=4, lam=None):
    g = geometry(res)
    op = Dense(transport_matrix(g, card(0.05), POSE.float(), quadrature=q)[0], (126, 126), res)
    truth = area_resample(gt, res).float()
    rows = {}
    t = time.perf_counter()
    best = None
    for lm in [lam] if lam is not None else LAMS:
        f, hist = tv_fista(op, y, lm, max_iter=1000, tol=1e-6)
        m = compare(f, truth)
        if best is None or m["psnr"] > best[1]["psnr"]:
            best = (lm, m, f, hist.n_iter)
    rows["tv"] = {**best[1], "lam": best[0], "iterations": best[3], "seconds": time.perf_counter() - t}
    op64 = Dense(op.A.double(), (126, 126), res)
    ls = least_squares(op64, y.double())
    rows["least_squares"] = compare(ls, truth)
    lam_t, tk, _ = select_lambda(lambda lm: tikhonov(op64, y.double(), lm), truth.double(), TIKHONOV_GRID)
    rows["tikhonov"] = {**compare(tk, truth), "lam": lam_t}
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

    table, results = [], {"machine": machine(), "fig5": {}, "fig7": {}}
    figs = []
    for res in ((50, 50), (40, 40), (25, 25)):
        rows, imgs = reconstruct(ys[None], res, gt)  # ys[None]: the photo without ambient light
        results["fig5"][f"{res[0]}x{res[1]}"] = rows
        table.append(
            {
                "N": f"{res[0]}x{res[1]}",
                "TV_psnr": rows["tv"]["psnr"],
                "TV_ssim": rows["tv"]["ssim"],
                "LS_psnr": rows["least_squares"]["psnr"],
                "Tik_psnr": rows["tikhonov"]["psnr"],
                "TV_gain_dB": rows["tv"]["psnr"]
                - max(rows["least_squares"]["psnr"], rows["tikhonov"]["psnr"]),
                "TV_lam": rows["tv"]["lam"],
            }
        )
        figs.append((res, imgs))
    print(f"machine: {machine()}\nFigure 5 (known occluder, 45 dB):")
    print_table(table, list(table[0]), {k: ".2f" for k in table[0] if k not in ("N",)})

    amb = []
    lam50 = results["fig5"]["50x50"]["tv"]["lam"]
    for sbr in (None, 1.0, 0.5):
        rows, imgs = reconstruct(ys[sbr], (50, 50), gt, lam=lam50)
        results["fig7"][str(sbr)] = rows
        amb.append(
            {
                "SBR": "inf" if sbr is None else f"{sbr:g}",
                "TV_psnr": rows["tv"]["psnr"],
                "TV_ssim": rows["tv"]["ssim"],
                "imgs": imgs,
            }
        )
    for a in amb:
        a["loss_dB"] = amb[0]["TV_psnr"] - a["TV_psnr"]
    print("\nFigure 7 (ambient light, 50x50, lam fixed at the no-ambient best):")
    print_table(
        amb, ["SBR", "TV_psnr", "TV_ssim", "loss_dB"], {"TV_psnr": ".2f", "TV_ssim": ".3f", "loss_dB": ".2f"}
    )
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
    f7 = figure_reconstruction({f"SBR {a['SBR']}": a["imgs"]["TV-FISTA"] for a in amb}, geometry((50, 50)))
    f7.savefig(RESULTS / "fig7.png", dpi=100)
    print(f"wrote {RESULTS / 'fig5_fig7.json'}, fig5.png, fig7.png")


if __name__ == "__main__":
    main()
