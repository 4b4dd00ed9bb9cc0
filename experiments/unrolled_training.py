"""Learning the unrolled TV-FISTA's step sizes and λ (issue 3, item 3).

The D11 geometry with the Table 1 card at its known pose; random piecewise-constant colour scenes
(discs and rectangles on a dark background, 50^2) rendered with 4 x 4 sources per truth pixel on a
252^2 wall, binned to 63^2, 45 dB; recovery at 25^2 with 6 x 6 sources per patch (a finer
simulation than the inversion). `UnrolledTVFISTA` with K iterations starts from the classical
algorithm (λ = the shipped 1e-3, steps 1 / (1.05 L)) and learns per-iteration steps and λ by Adam on
the MSE against the truth of training photos; PSNR on held-out photos at the same K is compared
with the classical K-iteration solver and with the converged classical solver (200 iterations).

Run:  python experiments/unrolled_training.py [--K 8] [--steps 200]
Writes results/unrolled_training.json and .png.
"""

from __future__ import annotations

import argparse
import time

import torch
from _common import RESULTS, machine, write_json

from torchperiscope.geometry import Geometry, ScenePlane, Wall
from torchperiscope.metrics import psnr
from torchperiscope.occluders import card
from torchperiscope.simulate import simulate_photo
from torchperiscope.solvers import UnrolledTVFISTA, tv_fista
from torchperiscope.transport import transport_operator

POSE = torch.tensor([[0.52, 0.57, 0.30]], dtype=torch.float64)


def geometry(scene, wall) -> Geometry:
    return Geometry(
        ScenePlane((0.021, 0.429), (0.136, 0.4445), scene), Wall(1.03, (0.521, 0.9582), (0.048, 0.4852), wall)
    )


def random_scenes(n: int, size: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3, size, size) dark scenes with 3-6 random coloured discs and rectangles (radiance 0-1)."""
    zz, xx = torch.meshgrid(
        torch.linspace(0, 1, size, dtype=torch.float64),
        torch.linspace(0, 1, size, dtype=torch.float64),
        indexing="ij",
    )
    out = 0.05 * torch.ones(n, 3, size, size, dtype=torch.float64)
    for i in range(n):
        for _ in range(int(torch.randint(3, 7, (1,), generator=gen))):
            c = torch.rand(3, generator=gen, dtype=torch.float64)
            cz, cx, r1, r2 = torch.rand(4, generator=gen, dtype=torch.float64).tolist()
            if torch.rand(1, generator=gen) < 0.5:
                mask = (zz - cz) ** 2 + (xx - cx) ** 2 <= (0.08 + 0.15 * r1) ** 2
            else:
                mask = ((zz - cz).abs() <= 0.05 + 0.2 * r1) & ((xx - cx).abs() <= 0.05 + 0.2 * r2)
            out[i][:, mask] = c[:, None]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--K", type=int, default=8, help="unrolled iterations")
    ap.add_argument("--steps", type=int, default=200, help="Adam steps")
    ap.add_argument("--train", type=int, default=32)
    ap.add_argument("--test", type=int, default=16)
    args = ap.parse_args()
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    truth_hi = random_scenes(args.train + args.test, 50, gen)
    sim = simulate_photo(
        truth_hi,
        geometry((50, 50), (63, 63)),
        card(0.05),
        POSE,
        photo_resolution=(252, 252),
        quadrature=4,
        snr_db=45,
        generator=gen,
    )
    y = sim.photo.float()
    truth = torch.nn.functional.avg_pool2d(truth_hi, 2).float()  # the 25^2 truth (exact area average)
    op = transport_operator(geometry((25, 25), (63, 63)), card(0.05), POSE.float(), quadrature=6)
    t_data = time.perf_counter() - t0
    ytr, yte, ftr, fte = y[: args.train], y[args.train :], truth[: args.train], truth[args.train :]
    lam0 = 1e-3

    def test_psnr(f):
        return float(torch.stack([psnr(f[i : i + 1], fte[i : i + 1]) for i in range(len(fte))]).mean())

    classical_K = test_psnr(tv_fista(op, yte, lam0, max_iter=args.K, tol=0.0)[0])
    converged = test_psnr(tv_fista(op, yte, lam0, max_iter=200, tol=1e-6)[0])
    net = UnrolledTVFISTA(args.K, lam0, learn_lam=True, learn_step=True)
    with torch.no_grad():
        init = test_psnr(net(op, yte))
    opt = torch.optim.Adam(net.parameters(), lr=0.05)
    curve = []
    t0 = time.perf_counter()
    for step in range(args.steps):
        idx = torch.randperm(args.train, generator=gen)[:8]
        opt.zero_grad()
        loss = (net(op, ytr[idx]) - ftr[idx]).square().mean()
        loss.backward()
        opt.step()
        curve.append(float(loss.detach()))
        if step % 10 == 9 or step == args.steps - 1:
            with torch.no_grad():
                held_out = test_psnr(net(op, yte))
                print(f"step {step + 1}: train MSE {curve[-1]:.4g}, held-out PSNR {held_out:.2f} dB")
    t_train = time.perf_counter() - t0
    with torch.no_grad():
        learned = test_psnr(net(op, yte))
    res = dict(
        K=args.K,
        steps=args.steps,
        n_train=args.train,
        n_test=args.test,
        lam0=lam0,
        psnr_classical_K=classical_K,
        psnr_unrolled_init=init,
        psnr_learned_K=learned,
        psnr_converged_200=converged,
        learned_lam=float(net.log_lam.detach().exp()),
        learned_steps=net.log_step.detach().exp().tolist(),
        train_mse=curve,
        seconds_data=t_data,
        seconds_train=t_train,
    )
    print(
        f"\nHeld-out PSNR at K = {args.K} ({machine()}): classical {classical_K:.2f} dB, unrolled at init "
        f"{init:.2f} dB, learned {learned:.2f} dB (+{learned - classical_K:.2f}); converged classical "
        f"(200 it.) {converged:.2f} dB. Learned lambda {res['learned_lam']:.3g}; training {t_train:.0f} s."
    )
    write_json("unrolled_training.json", res)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.4))
    ax[0].plot(curve)
    ax[0].set(xlabel="Adam step", ylabel="train MSE", yscale="log")
    ax[1].bar(
        ["classical K", "learned K", "classical 200"],
        [classical_K, learned, converged],
        color=["C0", "C1", "C2"],
    )
    ax[1].set(ylabel="held-out PSNR [dB]", ylim=(min(classical_K, learned, converged) - 1, None))
    fig.suptitle(f"Unrolled TV-FISTA, K = {args.K}: learned steps and λ", fontsize=10)
    fig.tight_layout()
    fig.savefig(RESULTS / "unrolled_training.png", dpi=120)


if __name__ == "__main__":
    main()
