"""Figures for reports: photos, scenes (in metres, as seen from the wall), score maps, curves.

Linear images are shown sRGB-encoded (colour-science) after scaling their 99.5th percentile to 1.
Scenes are drawn with ``extent = (x_max, x_min, z_min, z_max)``: column 0 (largest x) on the left,
as the hidden plane is seen from the wall, with axes in metres. matplotlib is imported lazily.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "display",
    "show_photo",
    "show_scene",
    "figure_photo",
    "figure_reconstruction",
    "figure_curves",
    "figure_score_map",
    "centre_extent",
    "figure_crb",
    "save_png",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def display(img: torch.Tensor | np.ndarray, scale: float | None = None) -> np.ndarray:
    """(3, h, w) linear RGB -> (h, w, 3) sRGB-encoded floats in [0, 1] for imshow."""
    import colour

    a = img.detach().cpu().double().numpy() if isinstance(img, torch.Tensor) else np.asarray(img, dtype=float)
    a = np.moveaxis(a, 0, -1) if a.ndim == 3 else a
    s = scale if scale is not None else float(np.percentile(a, 99.5)) or 1.0
    return np.clip(colour.cctf_encoding(np.clip(a / s, 0, 1), function="sRGB"), 0, 1)


def save_png(path, img: torch.Tensor, scale: float | None = None) -> None:
    """Write a (3, h, w) linear image as an 8-bit sRGB PNG."""
    plt = _plt()
    plt.imsave(str(path), display(img, scale))


def show_photo(ax, photo, wall, title="photo of the wall"):
    ax.imshow(display(photo), extent=(wall.x[0], wall.x[1], wall.z[0], wall.z[1]))
    ax.set(title=title, xlabel="x [m]", ylabel="z [m]")


def show_scene(ax, scene, geometry, title="", scale=None, cfov_polygon=None):
    """A scene (3, h, w) in metres (``analysis.scene_extent``), CFOV boundary dashed red when given."""
    from .analysis import plot_cfov, scene_extent

    ax.imshow(display(scene, scale), extent=scene_extent(geometry))
    ax.set(title=title, xlabel="x [m] (seen from the wall)", ylabel="z [m]")
    if cfov_polygon is not None:
        plot_cfov(ax, geometry, cfov_polygon)


def figure_photo(photo, wall, valid=None):
    """The photo (left) and, when given, its validity mask (right)."""
    plt = _plt()
    n = 1 if valid is None else 2
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4), squeeze=False)
    show_photo(axes[0, 0], photo, wall)
    if valid is not None:
        axes[0, 1].imshow(
            np.asarray(valid, dtype=float).reshape(np.shape(valid)[-2:]),
            cmap="gray",
            vmin=0,
            vmax=1,
            extent=(wall.x[0], wall.x[1], wall.z[0], wall.z[1]),
        )
        axes[0, 1].set(title="valid pixels", xlabel="x [m]")
    fig.tight_layout()
    return fig


def figure_reconstruction(scenes: dict, geometry, cfov_polygon=None):
    """Side-by-side scenes ``{title: (3, h, w)}`` on ``geometry.scene``, CFOV boundary over each."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.2 * len(scenes), 3.8), squeeze=False)
    for ax, (title, img) in zip(axes[0], scenes.items(), strict=True):
        show_scene(ax, img, geometry, title, cfov_polygon=cfov_polygon)
    fig.tight_layout()
    return fig


def figure_curves(curves: dict, xlabel="iteration", ylabel="objective", logy=True, sections=None):
    """Line plots ``{label: sequence}`` against 1, 2, ...; ``sections``: ``[(first, label), ...]``,
    each a block of the x axis from step ``first`` on (e.g. one soft width of a refinement, whose
    model differs from the last): the lines break there, marked by a dotted line labelled at the top."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    positive = True
    for label, ys in curves.items():
        ys = np.asarray(ys, dtype=float)
        if ys.size:
            x = np.arange(1, ys.size + 1)
            cuts = sorted({0, ys.size, *(f - 1 for f, _ in sections or () if 0 < f - 1 < ys.size)})
            line = None
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                kw = {"label": label} if line is None else {"color": line.get_color()}
                (line,) = ax.plot(x[a:b], ys[a:b], **kw)
            positive &= bool((ys[np.isfinite(ys)] > 0).all())
    if logy and positive:  # a log axis only for positive curves (an objective can reach 0 or below)
        ax.set_yscale("log")
    for first, text in sections or ():
        ax.axvline(first - 0.5, color="0.5", linestyle=":", linewidth=1)
        ax.annotate(
            text,
            (first - 0.5, 1),
            xycoords=("data", "axes fraction"),
            xytext=(3, -3),
            textcoords="offset points",
            va="top",
            fontsize=7,
            color="0.35",
        )
    ax.set(xlabel=xlabel, ylabel=ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def centre_extent(xs, ys) -> tuple[float, float, float, float]:
    """``imshow``'s extent for an image whose cells are centred on the grid ``xs`` x ``ys`` (each
    ascending, evenly spaced): half a cell beyond the first and last centres (a single value: +-1 mm)."""

    def edges(a):
        a = np.asarray(a, dtype=np.float64)
        half = (a[-1] - a[0]) / (len(a) - 1) / 2 if len(a) > 1 else 1e-3
        return float(a[0] - half), float(a[-1] + half)

    return (*edges(xs), *edges(ys))


def figure_score_map(score: np.ndarray, extent, truth=None, estimate=None, labels=("x [m]", "y [m]")):
    """A 2-D localization score slice with the truth (white +) and the estimate (red x); ``extent``
    the cells' outer edges (:func:`centre_extent` of the grid's centres)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 4))
    im = ax.imshow(np.asarray(score).T, origin="lower", extent=extent, aspect="auto", cmap="viridis")
    if truth is not None:
        ax.plot(*truth, "w+", ms=12, mew=2, label="truth")
    if estimate is not None:
        ax.plot(*estimate, "rx", ms=10, mew=2, label="estimate")
    if truth is not None or estimate is not None:
        ax.legend(loc="upper right")
    ax.set(xlabel=labels[0], ylabel=labels[1], title="localization score")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    return fig


def figure_emitter_scan(emitters, scores, chosen):
    """``localize.emitter_fit``'s check: each emitter profile's score at the estimate above the
    lowest (log units); the best's bar green, the profile the run chose (``chosen``) in orange, bar
    and label (one profile can be both: a green bar)."""
    plt = _plt()
    lead = np.asarray(scores, dtype=float)
    lead = lead - lead.min()
    best = int(lead.argmax())
    colours = [
        "tab:green" if i == best else "tab:orange" if list(e) == list(chosen) else "tab:blue"
        for i, e in enumerate(emitters)
    ]
    fig, ax = plt.subplots(figsize=(max(4.5, 0.55 * len(lead) + 2.0), 3.6))
    ax.bar(range(len(lead)), lead, color=colours)
    ax.set_xticks(range(len(lead)), [f"{e[0]:g} x {e[1]:g}" for e in emitters], rotation=45, ha="right")
    for tick, e in zip(ax.get_xticklabels(), emitters, strict=True):  # the run's, also where its bar is 0
        if list(e) == list(chosen):
            tick.set(color="tab:orange", fontweight="bold")
    ax.set(xlabel="cos exponents, horizontal x vertical", ylabel="score - lowest (log units)")
    ax.set_title("emitter profiles at the estimate", fontsize=10)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in ("tab:green", "tab:orange")]
    ax.legend(handles, ["best here", "the run's"], loc="upper left", fontsize=8)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def figure_crb(maps: dict, geometry, cfov_polygon=None):
    """log10 CRB maps ``{title: (h, w)}`` on a shared colour scale, CFOV boundary dashed red."""
    from .analysis import plot_cfov, scene_extent

    plt = _plt()
    fig, axes = plt.subplots(1, len(maps), figsize=(4.4 * len(maps), 3.8), squeeze=False)
    logs = {k: np.log10(np.clip(np.asarray(v, dtype=float), 1e-300, None)) for k, v in maps.items()}
    finite = np.concatenate([v[np.isfinite(v)] for v in logs.values()])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0, 1)
    for ax, (title, v) in zip(axes[0], logs.items(), strict=True):
        im = ax.imshow(v, extent=scene_extent(geometry), vmin=vmin, vmax=vmax)
        ax.set(title=title, xlabel="x [m] (seen from the wall)", ylabel="z [m]")
        if cfov_polygon is not None:
            plot_cfov(ax, geometry, cfov_polygon)
        fig.colorbar(im, ax=ax, label="log10 CRB")
    fig.tight_layout()
    return fig
