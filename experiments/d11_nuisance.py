"""Smooth nuisances in the D11 setup: room light (additive), lens vignetting and a wrong emitter
profile (multiplicative), and which free smooth wall term the localization should fit for them.

Each case simulates a D11 photo as ``experiments/d11_localization.py`` does (``configs/d11.yaml``
plus a ``simulate`` section: a 58 x 72 builtin truth, 8 x 8 sources per truth pixel, 1008^2 binned
to 126^2, 45 dB) with one mismatch or several: ``simulate_photo``'s random lamps at an SBR of 10
or 3 (the light a dark room still returns from its floor, ceiling and walls), cos^4 vignetting of
a camera 1.2 m from the wall, the LCD simulated as cos^1 x cos^12 but inverted with the shipped
cos^18. Each photo is localized and refined (tensor API, the published search box) with four
wall models:

* ``trusted``: ``d11.yaml`` as shipped (a constant background, the photometry trusted);
* ``background 2``: a free degree-2 wall polynomial added (``localize.background: 2``);
* ``gain 2``: a free degree-2 wall gain (``pipeline.with_gain(cfg, 2)``, what
  ``localize.gain_fallback`` reruns with);
* ``gain 2 + background 2``: both.

For the trusted estimate the table also gives the run's gain test (``analysis.gain_test`` on the
refinement's last model, the noise estimated from the photo, as ``pipeline.run`` does) and
whether the fallback's rule (``pipeline._gain_matters``) would take the gain mode.

Run:  python experiments/d11_nuisance.py   (about an hour on 2 cores)
Writes results/d11_nuisance.json and results/d11_nuisance.png.
"""

from __future__ import annotations

from pathlib import Path

from _common import RESULTS, error_bars, machine, print_table, simulate_localize_refine, write_json

from torchperiscope.analysis import gain_test, noise_sigma, rebinned_sigma
from torchperiscope.config import load_config
from torchperiscope.pipeline import _gain_matters, build_geometry, build_occluder, pose_tensor, with_gain

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "d11.yaml"
SIMULATE = ["simulate.scene=builtin:shapes", "simulate.resolution=[58, 72]"]
VIGNETTING, ROOM, EMITTER = "simulate.vignetting=1.2", "simulate.sbr={}", "simulate.emitter=[1, 12]"
CASES = {  # name: simulate overrides
    "right photometry": [],
    "right photometry, rings": ["simulate.scene=builtin:rings"],
    "room light SBR 10": [ROOM.format(10)],
    "room light SBR 10, seed 1": [ROOM.format(10), "simulate.seed=1"],
    "room light SBR 3": [ROOM.format(3)],
    "room light SBR 3, seed 1": [ROOM.format(3), "simulate.seed=1"],
    "vignetting 1.2 m": [VIGNETTING],
    "emitter cos^12": [EMITTER],
    "all three (SBR 10)": [ROOM.format(10), VIGNETTING, EMITTER],
}
MODES = {  # name: (overrides, gain degree)
    "trusted": ([], None),
    "background 2": (["localize.background=2"], None),
    "gain 2": ([], 2),
    "gain 2 + background 2": (["localize.background=2"], 2),
}


def _gain_test(cfg, run) -> dict:
    """The run's gain test at the trusted estimate, on the refinement's last model."""
    R = cfg.refine
    wall = tuple(R.wall_resolutions[-1])
    photo = run["sim"].photo
    sigma = rebinned_sigma(float(noise_sigma(photo)[0].square().mean().sqrt()), tuple(photo.shape[-2:]), wall)
    test = gain_test(
        photo,
        build_geometry(cfg, scene=R.scene_resolutions[-1], wall=wall),
        build_occluder(cfg),
        pose_tensor(cfg, run["ref"].position[0, :3].tolist()),
        sigma,
        background=cfg.localize.background,
        quadrature=cfg.localize.quadrature,
        width=R.widths[-1],
        emitter=cfg.model.emitter,
    )
    span = test.resolved_range()
    return dict(p=test.p_value, range=span, falls_back=_gain_matters(test.p_value, span))


def main() -> None:
    rows = []
    for case, extra in CASES.items():
        for mode, (over, gain) in MODES.items():
            cfg = load_config(CONFIG, [*SIMULATE, *extra, *over])
            cfg = with_gain(cfg, gain) if gain is not None else cfg
            run = simulate_localize_refine(cfg)
            row = dict(
                case=case,
                mode=mode,
                **{k: run[k] for k in ("loc_mm", "refined_mm", "t_localize", "t_refine")},
            )
            if mode == "trusted":
                row["gain_test"] = _gain_test(cfg, run)
            rows.append(row)
            test = row.get("gain_test")
            note = "" if test is None else f", gain test p {test['p']:.2g} range {100 * test['range']:.1f} %"
            print(f"{case}, {mode}: {row['loc_mm']:.1f} -> {row['refined_mm']:.1f} mm{note}", flush=True)
    print(f"\nD11 with smooth nuisances, simulated ({machine()})")
    table = [
        dict(
            case=c,
            **{m: next(r["refined_mm"] for r in rows if r["case"] == c and r["mode"] == m) for m in MODES},
        )
        for c in CASES
    ]
    print_table(table, ["case", *MODES], {m: ".1f" for m in MODES})
    R = load_config(CONFIG).refine
    models = dict(scene=R.scene_resolutions, wall=R.wall_resolutions, widths=R.widths)
    write_json("d11_nuisance.json", dict(rows=rows, refine_models=models))
    _plot(table)


def _plot(table) -> None:
    error_bars(
        [t["case"] for t in table],
        {m: [t[m] for t in table] for m in MODES},
        "D11, simulated: which free smooth wall term for which nuisance",
        RESULTS / "d11_nuisance.png",
    )


if __name__ == "__main__":
    main()
