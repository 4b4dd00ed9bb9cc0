"""Refinement-step benchmark: the pose objective and its gradient (one L-BFGS evaluation).

D11 geometry, card + bar, the LCD emitter (cos^1 x cos^18), a photo rendered finer than the model
(29 x 36 truth, 4 x 4 sources per block, 126^2 wall, white noise). For each refinement model of the
shipped configs (scene x wall, soft width) and each score (``evidence``: Table 1, D11; ``profile``:
lit rooms), the median wall time of objective + gradient, and the gradient's relative error
against central finite differences of the objective (step 1 um), the accuracy the speed buys.
The gradient is the closed form of ``localization._ScoreGradient`` (the envelope theorem) through
the transport's own blocked backward. Writes ``results/bench_refine.json`` and ``.png``.

    python experiments/bench_refine.py [--quick]
"""

from __future__ import annotations

import argparse

import torch
from _common import RESULTS, machine, median_time, print_table, write_json

from torchperiscope.geometry import Geometry, ScenePlane, Wall
from torchperiscope.localization import refinement_objective
from torchperiscope.occluders import card_with_bar
from torchperiscope.transport import render

TRUTH = [[0.475, 0.570, 0.214]]
START = [[0.477, 0.567, 0.215]]  # 3.7 mm off: where a refinement starts
MODELS = [((24, 24), (42, 42), 0.5), ((32, 32), (63, 63), 0.25), ((48, 48), (63, 63), 0.25)]


def geometry(scene, wall) -> Geometry:
    return Geometry(
        ScenePlane((0.021, 0.429), (0.136, 0.4445), scene), Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), wall)
    )


def photo() -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    f = torch.rand(1, 3, 29, 36, generator=gen, dtype=torch.float64)
    y = render(
        f,
        geometry((29, 36), (126, 126)),
        card_with_bar(0.075),
        torch.tensor(TRUTH),
        quadrature=4,
        emitter=(1, 18),
    ).double()
    return y + 1e-3 * y.mean() * torch.randn(y.shape, generator=gen, dtype=torch.float64)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="the two smaller models, 2 repeats")
    args = ap.parse_args()
    y, occ = photo(), card_with_bar(0.075)
    rows = []
    for scene, wall, width in MODELS[:2] if args.quick else MODELS:
        g = geometry(scene, wall)
        for method in ("evidence", "profile"):
            kw = dict(method=method, background=0, quadrature=2, width=width, emitter=(1, 18), _cache={})

            def step(kw=kw, g=g):
                p = torch.tensor(START, dtype=torch.float64, requires_grad=True)
                loss = refinement_objective(p, y, g, occ, **kw).sum()
                loss.backward()
                return float(loss), p.grad[0].clone()

            seconds, (loss, grad) = median_time(step, repeats=2 if args.quick else 5)
            h, fd = 1e-6, []
            with torch.no_grad():
                for e in torch.eye(3, dtype=torch.float64):
                    p = torch.tensor(START, dtype=torch.float64)
                    plus = refinement_objective(p + h * e, y, g, occ, **kw).sum()
                    minus = refinement_objective(p - h * e, y, g, occ, **kw).sum()
                    fd.append(float(plus - minus) / (2 * h))
            fd = torch.tensor(fd, dtype=torch.float64)
            rows.append(
                dict(
                    model=f"{scene[0]}^2 x {wall[0]}^2, w {width:g}",
                    method=method,
                    seconds=seconds,
                    grad_rel_error=float((grad - fd).norm() / fd.norm()),
                    loss=loss,
                )
            )
            print_table(
                rows[-1:],
                ["model", "method", "seconds", "grad_rel_error"],
                {"seconds": ".3f", "grad_rel_error": ".1e"},
            )
    print(f"\n{machine()}")
    print_table(
        rows, ["model", "method", "seconds", "grad_rel_error"], {"seconds": ".3f", "grad_rel_error": ".1e"}
    )
    write_json("bench_refine.json", {"start": START, "truth": TRUTH, "rows": rows})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for method, marker in (("evidence", "o"), ("profile", "s")):
        r = [row for row in rows if row["method"] == method]
        ax.scatter(
            [row["seconds"] for row in r], [row["grad_rel_error"] for row in r], marker=marker, label=method
        )
        for row in r:
            ax.annotate(row["model"], (row["seconds"], row["grad_rel_error"]), fontsize=7)
    ax.set(
        xlabel="objective + gradient, s (median)",
        ylabel="gradient vs finite differences",
        yscale="log",
        title=f"refinement step, D11 ({machine()})",
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "bench_refine.png", dpi=120)


if __name__ == "__main__":
    main()
