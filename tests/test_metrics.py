"""Image-quality metrics: known values, dtype handling and bad input."""

import math

import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.metrics import compare, psnr, si_psnr, ssim

F64 = torch.float64
_I = torch.tensor([0])  # an index for index_fill


def _truth(gen) -> torch.Tensor:
    return torch.rand(2, 3, 9, 8, generator=gen, dtype=F64) + 0.1


def test_psnr_values_and_integer_images(gen):
    gt = torch.full((1, 1, 4, 4), 10.0, dtype=F64)
    assert abs(float(psnr(gt + 1.0, gt)[0]) - 20.0) < 1e-12  # peak 10, MSE 1
    x = gt + torch.randn(gt.shape, generator=gen, dtype=F64)
    torch.testing.assert_close(si_psnr(2.0 * x, gt), si_psnr(x, gt), rtol=1e-12, atol=0)
    counts = (255 * _truth(gen)).round().to(torch.uint8)
    noisy = counts.to(torch.int16) + 3
    torch.testing.assert_close(psnr(noisy, counts), psnr(noisy.double(), counts.double()), rtol=0, atol=0)
    mask = counts > 128
    assert psnr(mask, mask | (counts > 100)).dtype == F64
    assert abs(float(ssim(counts, counts)[0]) - 1.0) < 1e-9
    assert set(compare(noisy[:1], counts[:1])) == {"psnr", "si_psnr", "ssim"}


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda gt: psnr(gt, 0 * gt), r"ground truth: expected a positive maximum .* image\(s\) \[0, 1\]"),
        (lambda gt: ssim(-gt, -gt), "ground truth: expected a positive maximum"),
        (lambda gt: psnr(gt.index_fill(3, _I, math.nan), gt), "reconstruction: expected finite values"),
        (lambda gt: si_psnr(gt, gt.index_fill(2, _I, math.inf)), "ground truth: expected finite"),
        (lambda gt: psnr(gt.to(torch.complex128), gt), "reconstruction: expected real values, got dtype"),
        (lambda gt: ssim(gt, gt, window=0), "window: expected an odd integer >= 3, got 0"),
        (lambda gt: ssim(gt, gt, window=4.5), "window: expected an odd integer >= 3, got 4.5"),
        (lambda gt: ssim(gt, gt, window=4), "window: expected an odd integer >= 3, got 4"),
        (lambda gt: psnr(gt[..., :0, :0], gt[..., :0, :0]), "ground truth: expected .* no empty dimension"),
        (lambda gt: compare(gt[:0], gt[:0]), "ground truth: expected shape .* no empty dimension"),
        (lambda gt: psnr(gt[..., :4], gt), r"reconstruction: expected shape \(\*, 3, 9, 8\), got \(2, 3,"),
        (lambda gt: ssim(gt[:1], gt[0]), r"ground truth: expected shape \(B, C, h, w\), got \(3, 9, 8\)"),
    ],
)
def test_bad_input_raises_naming_the_argument(gen, call, match):
    with pytest.raises(PeriscopeError, match=match):
        call(_truth(gen))
