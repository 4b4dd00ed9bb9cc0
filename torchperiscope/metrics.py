"""Image-quality metrics for reconstructions against a ground truth (batched, (B, C, h, w)).

The peak value is the ground truth's maximum per image, so PSNR does not depend on the scene's
radiance units; it must be positive (a ground truth without a positive value has no PSNR or SSIM).
``si_psnr`` first fits the single best gain ``a`` (least squares, ``a x ~ gt``): a periscope image
is often right up to the unknown scale of the light. Integer and bool images are compared in
float64.
"""

from __future__ import annotations

import torch

from ._checks import PeriscopeError, check_batch, check_finite, check_shape

__all__ = ["psnr", "si_psnr", "ssim", "compare"]


def _pair(x: torch.Tensor, gt: torch.Tensor):
    b = check_shape(gt, ["B", "C", "h", "w"], "ground truth")
    check_shape(x, ["*", b["C"], b["h"], b["w"]], "reconstruction")
    check_batch(x, b["B"], "reconstruction")
    for name, t in (("reconstruction", x), ("ground truth", gt)):
        if t.is_complex():
            raise PeriscopeError(f"{name}: expected real values, got dtype {t.dtype}")
        check_finite(t, name)
    dt = torch.promote_types(x.dtype, gt.dtype)
    dt = dt if dt.is_floating_point else torch.float64
    return x.to(dt), gt.to(dt)


def _peak(gt: torch.Tensor) -> torch.Tensor:
    """The max of ``gt`` per image (B, 1, 1, 1); raises where it is not positive."""
    peak = gt.amax((1, 2, 3), keepdim=True)
    bad = (peak <= 0).flatten().nonzero().flatten().tolist()
    if bad:
        raise PeriscopeError(
            f"ground truth: expected a positive maximum (the peak) in every image, got "
            f"{peak.flatten()[bad].tolist()} in image(s) {bad}"
        )
    return peak


def psnr(x: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """PSNR in dB per image (B,), peak = max of ``gt`` per image."""
    x, gt = _pair(x, gt)
    mse = ((x - gt) ** 2).mean((1, 2, 3))
    peak = _peak(gt).flatten()
    return 10 * torch.log10(peak**2 / mse.clamp_min(torch.finfo(x.dtype).tiny))


def si_psnr(x: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Scale-invariant PSNR (B,): PSNR of ``a x`` with ``a = <x, gt> / <x, x>`` per image."""
    x, gt = _pair(x, gt)
    a = (x * gt).sum((1, 2, 3)) / (x * x).sum((1, 2, 3)).clamp_min(torch.finfo(x.dtype).tiny)
    return psnr(a[:, None, None, None] * x, gt)


def ssim(x: torch.Tensor, gt: torch.Tensor, window: int = 7) -> torch.Tensor:
    """Mean SSIM per image (B,) (kornia's Gaussian-window SSIM), both scaled by gt's peak.

    ``window``: an odd integer >= 3, reduced to the largest odd size that fits the image."""
    import kornia

    if not isinstance(window, int) or isinstance(window, bool) or window < 3 or window % 2 == 0:
        raise PeriscopeError(f"window: expected an odd integer >= 3, got {window!r}")
    x, gt = _pair(x, gt)
    peak = _peak(gt)
    w = min(window, *gt.shape[-2:])
    w -= 1 - w % 2  # odd window
    x = x.expand_as(gt)
    return kornia.metrics.ssim(x / peak, gt / peak, w, max_val=1.0).mean((1, 2, 3))


def compare(x: torch.Tensor, gt: torch.Tensor) -> dict[str, float]:
    """PSNR, scale-invariant PSNR and SSIM of the first image, as floats (for reports)."""
    return {"psnr": float(psnr(x, gt)[0]), "si_psnr": float(si_psnr(x, gt)[0]), "ssim": float(ssim(x, gt)[0])}
