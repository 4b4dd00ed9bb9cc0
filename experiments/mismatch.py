"""Photometric mismatch: what lens vignetting, an uneven wall and a wrong emitter profile do to the
dark-room pipeline, and what the remedies buy back.

The paper's synthetic photo (``configs/paper_synthetic.yaml``: Table 1's card, a 100^2 truth, a
1008^2 photo with 8 x 8 sources per truth pixel, 45 dB, binned to 126^2, the 12 cm search box),
with one mismatch each, reconstructed through ``torchperiscope reconstruct`` (pipeline.reconstruct,
the photo saved as .npy) with:

* ``trusted``: the shipped config, which trusts the photo's photometry;
* ``flat``: the camera's flat-field frame divided out (``photo.flat``; 16 averaged exposures at
  the photo's SNR, as ``simulate.flat_frame`` makes them) -- for the lens's vignetting only: a flat
  of the lens does not see the wall's albedo;
* ``gain``: a free degree-2 wall gain (``localize.gain: 2``, ``refine.max_step: 0.04``,
  ``refine.spread: [0.01]``);
* ``emitter fit``: ``localize.emitter_fit`` over ``EMITTERS`` (one search per profile, the run
  modelling the one whose search scores best), for the emitter mismatch and the right photo.

Mismatches: cos^4 vignetting of a camera 1.5 m and 0.8 m from the wall (0.92 and 0.76 in the
corners), a wall albedo varying by 5 % and 15 % (linear and cross terms), and an LCD-like emitter
(cos^1 horizontally, cos^18 vertically, the published D11 model) inverted as Lambertian.

Run:  python experiments/mismatch.py [--quick]   (--quick: none and vignetting 1.5 m only)
Writes results/mismatch.json and results/mismatch.png.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch
from _common import finish_error_psnr, machine, print_table, reconstruct_recorded, write_json

from torchperiscope.config import load_config
from torchperiscope.geometry import area_resample
from torchperiscope.metrics import compare
from torchperiscope.pipeline import build_geometry, simulate_from_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper_synthetic.yaml"
TRUTH = np.array([0.52, 0.57, 0.30])
GAIN = ["localize.gain=2", "refine.max_step=0.04", "refine.spread=[0.01]"]
EMITTERS = "[[0, 0], [1, 6], [1, 12], [1, 18], [1, 25]]"  # localize.emitter_fit's profiles


def _albedo(cfg, amplitude: float) -> torch.Tensor:
    """(H, W) wall albedo relative to its mean: ``1 + a (0.6 u - 0.4 v + 0.5 u v)``, u, v in [-1, 1]."""
    x, z = build_geometry(cfg).wall.grid()
    u = (x[None] - sum(cfg.wall.x) / 2) / ((cfg.wall.x[1] - cfg.wall.x[0]) / 2)
    v = (z[:, None] - sum(cfg.wall.z) / 2) / ((cfg.wall.z[1] - cfg.wall.z[0]) / 2)
    return 1 + amplitude * (0.6 * u - 0.4 * v + 0.5 * u * v)


CASES = {  # name: (simulate overrides, albedo amplitude, remedies)
    "none": ([], 0.0, ("trusted", "gain", "emitter fit")),
    "vignetting 1.5 m": (
        ["simulate.vignetting=1.5", "simulate.flat_frame=true"],
        0.0,
        ("trusted", "flat", "gain"),
    ),
    "vignetting 0.8 m": (
        ["simulate.vignetting=0.8", "simulate.flat_frame=true"],
        0.0,
        ("trusted", "flat", "gain"),
    ),
    "albedo 5 %": ([], 0.05, ("trusted", "gain")),
    "albedo 15 %": ([], 0.15, ("trusted", "gain")),
    "LCD emitter, Lambertian model": (["simulate.emitter=[1, 18]"], 0.0, ("trusted", "gain", "emitter fit")),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="none and vignetting 1.5 m only")
    args = ap.parse_args()
    cases = {k: v for k, v in CASES.items() if not args.quick or k in ("none", "vignetting 1.5 m")}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, (sim_over, albedo, remedies) in cases.items():
            sim_cfg = load_config(CONFIG, sim_over)
            sim, gt, _ = simulate_from_config(sim_cfg)
            photo = sim.photo[0]
            if albedo:
                photo = photo * _albedo(sim_cfg, albedo)
            np.save(tmp / "photo.npy", photo.numpy())
            if sim.flat_frame is not None:
                np.save(tmp / "flat.npy", sim.flat_frame[0].numpy())
            for remedy in remedies:
                over = {
                    "trusted": [],
                    "flat": [f"photo.flat={tmp / 'flat.npy'}"],
                    "gain": GAIN,
                    "emitter fit": [f"localize.emitter_fit={EMITTERS}"],
                }[remedy]
                res, caught, wall, scene = reconstruct_recorded(
                    tmp / "photo.npy", CONFIG, over, tmp / f"run-{len(rows)}"
                )
                truth = area_resample(gt[None].double(), tuple(sim_cfg.scene.resolution))
                loc = res["localization"]["position"]
                crb = res.get("pose_crb", {})
                rows.append(
                    dict(
                        case=name,
                        remedy=remedy,
                        loc_mm=1e3 * float(np.linalg.norm(np.asarray(loc) - TRUTH)),
                        refined_mm=1e3 * float(np.linalg.norm(np.asarray(res["occluder_position"]) - TRUTH)),
                        psnr=compare(scene, truth)["psnr"],
                        crb_max_mm=1e3 * max(crb.get("std_m", [float("nan")])),
                        chi2_max=max(crb.get("fit_chi2", [float("nan")])),
                        gain_p=crb.get("gain_test", {}).get("p_value", float("nan")),
                        warned=_warned(res, caught),
                        emitter="cos^{:g} x cos^{:g}".format(
                            *res.get("emitter_fit", {}).get("emitter", (0, 0))
                        ),
                        seconds=wall,
                        position=res["occluder_position"],
                    )
                )
                r = rows[-1]
                print(
                    f"{name}, {remedy}: {r['loc_mm']:.1f} -> {r['refined_mm']:.1f} mm, {r['psnr']:.2f} dB, "
                    f"bound {r['crb_max_mm']:.1f} mm, chi2 {r['chi2_max']:.2f} ({wall:.0f} s)",
                    flush=True,
                )
    print(f"\nPhotometric mismatch, configs/paper_synthetic.yaml ({machine()})")
    cols = [
        "case",
        "remedy",
        "loc_mm",
        "refined_mm",
        "psnr",
        "crb_max_mm",
        "chi2_max",
        "gain_p",
        "warned",
        "emitter",
        "seconds",
    ]
    print_table(rows, cols, {**{c: ".2f" for c in cols[2:]}, "gain_p": ".1e"})
    write_json(
        "mismatch.json", dict(rows=rows, truth=TRUTH.tolist(), gain_overrides=GAIN, emitter_fit=EMITTERS)
    )
    _plot(rows)


def _warned(res: dict, caught) -> str:
    """Which of the kept run's checks warned (the pose bound, the fit's chi-square, the gain test,
    a known pose's check), and ``emitter`` where the run modelled another emitter profile than the
    configured one."""
    said = [w for st in res["stages"].values() for w in st.get("warnings", [])]
    keys = {"bounds the occluder position": "bound", "explains the photo only": "fit", "photometry:": "gain"}
    keys["the photo prefers a pose"] = "pose"  # the pose check of a known pose
    out = [v for k, v in keys.items() if any(k in w for w in said)]
    out += ["emitter"] if any("model.emitter: the profile" in str(w.message) for w in caught) else []
    return " ".join(out) or "-"


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys(r["case"] for r in rows))
    remedies = ["trusted", "flat", "gain", "emitter fit"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    w = 0.8 / len(remedies)
    for j, remedy in enumerate(remedies):
        for i, case in enumerate(cases):
            r = next((r for r in rows if r["case"] == case and r["remedy"] == remedy), None)
            if r is None:
                continue
            lab = (
                remedy
                if i == 0 or not any(x["remedy"] == remedy for x in rows if x["case"] in cases[:i])
                else None
            )
            ax[0].bar(i + j * w, r["refined_mm"], w, color=f"C{j}", label=lab)
            ax[1].bar(i + j * w, r["psnr"], w, color=f"C{j}")
    finish_error_psnr(fig, ax, cases, w, 5, "mismatch.png", rotation=25)


if __name__ == "__main__":
    main()
