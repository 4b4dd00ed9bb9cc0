"""Localization in the D11 setup (an LCD scene, cos^1 x cos^18 emitter, the 7.5 cm card on its bar),
simulated: how the search may blur with a directional emitter.

Each case simulates a D11 photo (``configs/d11.yaml`` plus a ``simulate`` section: a 58 x 72
builtin truth, 8 x 8 sources per truth pixel, a 1008^2 wall binned to 126^2, 45 dB, the emitter
of the model) and runs ``localize`` + ``refine`` over the published search box with three search
schedules: as shipped (sharp model shadows, the photo and the model blurred alike with sds
``[4, 4, 2, 1]`` model-wall pixels, ``localize.blur``), and with soft model shadows of widths
``[1.5, 1.5, 0.75, 0.5]`` (the previous ``d11.yaml``) or ``[3, 3, 1.5, 0.75]`` (Table 1's card)
and the photo left sharp: a blurred model is not the binned photo, and with the LCD's strong
vertical falloff or a smooth scene that prefers poses centimetres away.

Run:  python experiments/d11_localization.py
Writes results/d11_localization.json and results/d11_localization.png.
"""

from __future__ import annotations

from pathlib import Path

from _common import RESULTS, error_bars, machine, print_table, simulate_localize_refine, write_json

from torchperiscope.config import load_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "d11.yaml"
SIMULATE = ["simulate.scene=builtin:shapes", "simulate.resolution=[58, 72]"]
CASES = {  # name: extra overrides
    "shapes, measured pose": [],
    "shapes, noise seed 1": ["simulate.seed=1"],
    "shapes at (0.50, 0.60, 0.25)": ["simulate.position=[0.50, 0.60, 0.25]"],
    "shapes at (0.40, 0.45, 0.12)": ["simulate.position=[0.40, 0.45, 0.12]"],
    "rings, measured pose": ["simulate.scene=builtin:rings"],
}
SCHEDULES = {
    "shipped: blur [4, 4, 2, 1], widths 0.25": [],
    "soft widths [1.5, 1.5, 0.75, 0.5]": ["localize.blur=null", "localize.widths=[1.5, 1.5, 0.75, 0.5]"],
    "Table 1's soft widths [3, 3, 1.5, 0.75]": ["localize.blur=null", "localize.widths=[3, 3, 1.5, 0.75]"],
}


def main() -> None:
    rows = []
    for case, extra in CASES.items():
        for schedule, widths in SCHEDULES.items():
            run = simulate_localize_refine(load_config(CONFIG, [*SIMULATE, *extra, *widths]))
            rows.append(
                dict(
                    case=case,
                    schedule=schedule,
                    stages_mm=[run["err"](st["best"][0]) for st in run["loc"].stages],
                    **{k: run[k] for k in ("loc_mm", "refined_mm", "t_localize", "t_refine")},
                    truth=run["truth"].tolist(),
                )
            )
            r = rows[-1]
            print(
                f"{case}, {schedule}: {r['loc_mm']:.1f} -> {r['refined_mm']:.1f} mm "
                f"({r['t_localize'] + r['t_refine']:.0f} s)",
                flush=True,
            )
    print(f"\nD11 localization, simulated ({machine()})")
    print_table(
        rows,
        ["case", "schedule", "loc_mm", "refined_mm", "t_localize", "t_refine"],
        {c: ".1f" for c in ("loc_mm", "refined_mm", "t_localize", "t_refine")},
    )
    write_json("d11_localization.json", dict(rows=rows))
    _plot(rows)


def _plot(rows) -> None:
    cases = list(dict.fromkeys(r["case"] for r in rows))
    mm = {(r["case"], r["schedule"]): r["refined_mm"] for r in rows}
    error_bars(
        cases,
        {sch: [mm[c, sch] for c in cases] for sch in SCHEDULES},
        "D11, simulated: blurring the photo and the model alike, or the model only",
        RESULTS / "d11_localization.png",
    )


if __name__ == "__main__":
    main()
