"""Geometry mismatch: what errors in the measured geometry cost the dark-room pipeline.

A real setup is measured with a tape and a camera: the FOV rectangle on the wall, the wall's
distance from the scene plane, the scene rectangle, the camera's roll are all known to a few mm or a
fraction of a degree. The paper's synthetic photo (``configs/paper_synthetic.yaml``: Table 1's card
at (0.52, 0.57, 0.30), a 100^2 truth, a 1008^2 photo with 8 x 8 sources per truth pixel, 45 dB,
binned to 126^2, the 12 cm search box) is simulated once with the shipped geometry and then
reconstructed through ``torchperiscope reconstruct`` (pipeline.reconstruct) with one measurement
off each:

* the FOV shifted 5 mm right or up on the wall (``wall.x`` / ``wall.z``): the same photo is then
  explained exactly by the occluder *and* the scene shifted by those 5 mm (every shadow line moves
  with them), so the consistent estimate lies 5 mm off the truth (``offset_mm``: the error from that
  shifted truth), and only the scene rectangle's edges differ;
* the FOV 1 % larger (``wall.x`` and ``wall.z`` about their centres), the wall 1 cm nearer or
  farther (``wall.depth``), the scene rectangle 1 cm right (``scene.x``);
* the camera rolled 0.5 degrees (the binned photo rotated about its centre: corners clicked 0.5
  degrees off);
* a measured pose given instead of a search, 2 to 10 mm off (``KNOWN``; ``offset_mm`` is then 0:
  the pose is the given one): what the scene loses, and the pipeline's pose check (``check_gain``,
  ``pose_check.score_gain``: how much better the photo explains the pose a few refinement
  iterations reach from it);
* the card not parallel to the wall (simulated rotated about its lower-left corner: 5 degrees
  about z, yaw, or about x, tilt, or 2 degrees about y, roll; modelled parallel; these photos
  rendered coarser, ``ROTATED_SIM``, beside a parallel card's rendered alike).

Per case: the localization and refinement errors from the truth, PSNR and scale-invariant PSNR of
the recovered scene against the truth, and which of the run's checks warned.

Run:  python experiments/geometry_mismatch.py [--cases TEXT]   (only the cases whose name has TEXT)
Writes results/geometry_mismatch.json and results/geometry_mismatch.png.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from _common import finish_error_psnr, machine, print_table, reconstruct_recorded, write_json
from mismatch import _warned
from scipy.ndimage import rotate

from torchperiscope.config import load_config
from torchperiscope.geometry import area_resample
from torchperiscope.metrics import compare
from torchperiscope.pipeline import simulate_from_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper_synthetic.yaml"
TRUTH = np.array([0.52, 0.57, 0.30])
# a measured pose given instead of a search (occluder.search null): the pipeline's pose check
KNOWN = {
    "right": np.zeros(3),
    "2 mm off in x": np.array([0.002, 0, 0]),
    "2 mm off in y": np.array([0, 0.002, 0]),
    "5 mm off in x": np.array([0.005, 0, 0]),
    "5 mm off in y": np.array([0, 0.005, 0]),
    "5 mm off in z": np.array([0, 0, 0.005]),
    "10 mm off in x": np.array([0.01, 0, 0]),
}
# a rotated card takes the general (non-separable) transport: the 1008^2 photo with 8 x 8 sources
# per truth pixel would take minutes, so those photos (and a parallel card's, to compare with) are
# rendered with 4 x 4 sources per truth pixel on a 504^2 wall (binned to 126^2): still 39 times the
# refinement model's sources and 64 times its wall pixels
ROTATED_SIM = ["simulate.photo_resolution=[504, 504]", "simulate.quadrature=4"]


def _cases(cfg) -> dict:
    """name: (config overrides, photo roll in degrees, (3,) offset of the consistent pose, m,
    simulation overrides)."""
    (x0, x1), (z0, z1), D = cfg.wall.x, cfg.wall.z, cfg.wall.depth
    cx, cz, s = (x0 + x1) / 2, (z0 + z1) / 2, 1.01
    none = np.zeros(3)
    return {
        "none": ([], 0.0, none),
        "FOV 5 mm right": ([f"wall.x=[{x0 + 0.005}, {x1 + 0.005}]"], 0.0, np.array([0.005, 0, 0])),
        "FOV 5 mm up": ([f"wall.z=[{z0 + 0.005}, {z1 + 0.005}]"], 0.0, np.array([0, 0, 0.005])),
        "FOV 1 % larger": (
            [
                f"wall.x=[{cx + s * (x0 - cx)}, {cx + s * (x1 - cx)}]",
                f"wall.z=[{cz + s * (z0 - cz)}, {cz + s * (z1 - cz)}]",
            ],
            0.0,
            none,
        ),
        "wall 1 cm nearer": ([f"wall.depth={D - 0.01}"], 0.0, none),
        "wall 1 cm farther": ([f"wall.depth={D + 0.01}"], 0.0, none),
        "scene 1 cm right": ([f"scene.x=[{cfg.scene.x[0] + 0.01}, {cfg.scene.x[1] + 0.01}]"], 0.0, none),
        "camera roll 0.5 deg": ([], 0.5, none),
        "card parallel (504^2, q4)": ([], 0.0, none, ROTATED_SIM),
        "card yaw 5 deg": ([], 0.0, none, [*ROTATED_SIM, "occluder.rotation=[0, 0, 0.0873]"]),
        "card tilt 5 deg": ([], 0.0, none, [*ROTATED_SIM, "occluder.rotation=[0.0873, 0, 0]"]),
        "card roll 2 deg": ([], 0.0, none, [*ROTATED_SIM, "occluder.rotation=[0, 0.0349, 0]"]),
        **{
            f"known pose {label}": (
                ["occluder.search=null", f"occluder.position={(TRUTH + d).tolist()}"],
                0.0,
                d,
            )
            for label, d in KNOWN.items()
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="", help="only the cases whose name contains this text")
    args = ap.parse_args()
    base = load_config(CONFIG)
    _, gt, _ = simulate_from_config(base)
    truth = area_resample(gt[None].double(), tuple(base.scene.resolution))
    rows, photos = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, (over, roll, offset, *sim_over) in _cases(base).items():
            if args.cases not in name:
                continue
            key = tuple(*sim_over)
            if key not in photos:  # the same noise draw (simulate.seed) for every photo
                photos[key] = simulate_from_config(load_config(CONFIG, list(key)))[0].photo[0].numpy()
            photo = photos[key]  # (C, H, W)
            if roll:  # about the centre, bilinear, the edge pixels repeated outwards
                photo = rotate(photo, roll, axes=(2, 1), reshape=False, order=1, mode="nearest")
            np.save(tmp / "photo.npy", photo)
            res, caught, wall, scene = reconstruct_recorded(
                tmp / "photo.npy", CONFIG, over, tmp / f"run-{len(rows)}"
            )
            m = compare(scene, truth)
            est, loc = (
                np.asarray(res["occluder_position"][:3]),
                np.asarray(res["localization"]["position"][:3]),
            )
            crb = res.get("pose_crb") or {}  # None with a known pose
            rows.append(
                dict(
                    case=name,
                    loc_mm=1e3 * float(np.linalg.norm(loc - TRUTH)),
                    refined_mm=1e3 * float(np.linalg.norm(est - TRUTH)),
                    offset_mm=1e3 * float(np.linalg.norm(est - TRUTH - offset)),
                    psnr=m["psnr"],
                    si_psnr=m["si_psnr"],
                    chi2_max=max(crb.get("fit_chi2", [float("nan")])),
                    gain_p=crb.get("gain_test", {}).get("p_value", float("nan")),
                    check_gain=res.get("pose_check", {}).get("score_gain", float("nan")),
                    warned=_warned(res, caught),
                    seconds=wall,
                    position=est.tolist(),
                )
            )
            r = rows[-1]
            print(
                f"{name}: {r['loc_mm']:.1f} -> {r['refined_mm']:.1f} mm ({r['offset_mm']:.1f} from the "
                f"consistent pose), {r['psnr']:.2f} dB (SI {r['si_psnr']:.2f}), chi2 {r['chi2_max']:.2f}, "
                f"warned {r['warned']} ({wall:.0f} s)",
                flush=True,
            )
    print(f"\nGeometry mismatch, configs/paper_synthetic.yaml ({machine()})")
    cols = [
        "case",
        "loc_mm",
        "refined_mm",
        "offset_mm",
        "psnr",
        "si_psnr",
        "chi2_max",
        "gain_p",
        "check_gain",
        "warned",
        "seconds",
    ]
    print_table(rows, cols, {**{c: ".2f" for c in cols[1:]}, "gain_p": ".1e"})
    write_json("geometry_mismatch.json", dict(rows=rows, truth=TRUTH.tolist()))
    _plot(rows)


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = [r["case"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(14, 4.2))
    w = 0.4
    i = np.arange(len(rows))
    ax[0].bar(i, [r["refined_mm"] for r in rows], w, color="C0", label="from the truth")
    shifted = [np.nan if r["case"].startswith("known pose") else r["offset_mm"] for r in rows]  # given
    ax[0].bar(i + w, shifted, w, color="C1", label="from the consistent pose")
    ax[0].set_ylim(0.3, 30)
    ax[1].bar(i, [r["psnr"] for r in rows], w, color="C0", label="PSNR")
    ax[1].bar(i + w, [r["si_psnr"] for r in rows], w, color="C1", label="scale-invariant PSNR")
    ax[1].set_ylim(0, 25)  # room for the legend above the bars
    ax[1].legend(fontsize=8, ncol=2, loc="upper right")
    finish_error_psnr(fig, ax, cases, w / 2, 5, "geometry_mismatch.png", rotation=25)


if __name__ == "__main__":
    main()
