"""Synthetic photographs: resampling, noise level, ambient level, reproducibility, finer model."""

from pathlib import Path

import pytest
import torch
from _setups import d11, pose

from torchperiscope._checks import PeriscopeError
from torchperiscope.geometry import Quadrature, Wall, area_matrix, area_resample, grid_quadrature
from torchperiscope.occluders import card
from torchperiscope.simulate import (
    add_noise,
    ambient_field,
    bin_photo,
    builtin_scene,
    simulate_photo,
    vignetting,
)
from torchperiscope.transport import render


def test_area_resample_is_exact_area_average(gen):
    x = torch.rand(2, 3, 10, 15, generator=gen, dtype=torch.float64)
    y = area_resample(x, (4, 6))  # non-integer factors 2.5
    torch.testing.assert_close(y.mean((-2, -1)), x.mean((-2, -1)))
    torch.testing.assert_close(area_resample(x, (5, 5)), torch.nn.functional.avg_pool2d(x, (2, 3)))
    # first output pixel of the 2.5 x 2.5 case: rows 0, 1 and half of row 2
    w = torch.tensor([1, 1, 0.5], dtype=torch.float64) / 2.5
    torch.testing.assert_close(y[0, 0, 0, 0], torch.einsum("i,j,ij->", w, w, x[0, 0, :3, :3]))


def test_noise_reaches_target_snr_and_is_reproducible():
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + 1
    y1, s = add_noise(x, 30, torch.Generator().manual_seed(3))
    y2, _ = add_noise(x, 30, torch.Generator().manual_seed(3))
    assert torch.equal(y1, y2)
    snr = 10 * torch.log10((x**2).mean() / ((y1 - x) ** 2).mean())
    assert abs(float(snr) - 30) < 0.1
    y3, _ = add_noise(x, None, torch.Generator().manual_seed(3), poisson_peak=1e4)
    rel = ((y3 - x) ** 2).mean() / x.mean() * 1e4 / x.max()
    assert 0.8 < float(rel) < 1.2  # shot-noise variance = signal in photon units
    # a fixed camera (reference = the signal): added light adds shot noise, the read noise stays
    amb = x + 2.0
    y4, s4 = add_noise(amb, 30, torch.Generator().manual_seed(3), reference=x)
    assert s4 == s
    torch.testing.assert_close(y4 - amb, y1 - x)
    y5, _ = add_noise(amb, None, torch.Generator().manual_seed(3), poisson_peak=1e4, reference=x)
    rel = ((y5 - amb) ** 2).mean() / amb.mean() * 1e4 / x.max()
    assert 0.8 < float(rel) < 1.2


def test_ambient_field_is_smooth_with_unit_mean(gen):
    b = ambient_field((2, 3, 20, 30), gen)
    torch.testing.assert_close(b.mean((-2, -1)), torch.ones(2, 3, dtype=torch.float64))
    assert float(b.min()) > 0.6 and float((b[..., 1:, :] - b[..., :-1, :]).abs().max()) < 0.05
    # physically shaped lamps, not the quadratic background the localization projects out
    z, x = torch.meshgrid(torch.linspace(-1, 1, 20, dtype=torch.float64), torch.linspace(-1, 1, 30,
                          dtype=torch.float64), indexing="ij")
    Q = torch.stack([torch.ones_like(x), x, z, x * x, z * z, x * z]).flatten(1).T
    r = b.flatten(2) - (b.flatten(2) @ torch.linalg.pinv(Q).T) @ Q.T
    assert float(r.abs().amax(-1).median()) > 1e-3


def test_farther_lamps_light_the_wall_more_smoothly():
    """The same draws with the lamps 2-4 instead of 0.3-1.5 wall widths away, or 5-6 wall widths
    up: the variation left after a quadratic fit is several times smaller; a distance range that
    is not in front of the wall, or an empty range, is refused, and the config carries both."""
    axis = [torch.linspace(-1, 1, n, dtype=torch.float64) for n in (20, 30)]
    z, x = torch.meshgrid(*axis, indexing="ij")
    Q = torch.stack([torch.ones_like(x), x, z, x * x, z * z, x * z]).flatten(1).T

    def left(b):  # per image: what a quadratic leaves, relative to the field's own range
        r = b.flatten(2) - (b.flatten(2) @ torch.linalg.pinv(Q).T) @ Q.T
        return r.abs().amax(-1) / (b.flatten(2).amax(-1) - b.flatten(2).amin(-1))

    near = left(ambient_field((8, 3, 20, 30), torch.Generator().manual_seed(4)))
    far = left(ambient_field((8, 3, 20, 30), torch.Generator().manual_seed(4), distance=(2.0, 4.0)))
    assert float((far / near).median()) < 0.25  # measured 0.17: 0.021 against 0.13 of the range
    ceiling = left(ambient_field((8, 3, 20, 30), torch.Generator().manual_seed(4), height=(5.0, 6.0)))
    assert float((ceiling / near).median()) < 0.25  # lamps 2-3 m up, as in a room
    for bad in ((0.0, 1.0), (2.0, 1.0), (1.0,)):
        with pytest.raises(PeriscopeError, match="distance"):
            ambient_field((1, 3, 20, 30), distance=bad)
    with pytest.raises(PeriscopeError, match="height: expected finite"):
        ambient_field((1, 3, 20, 30), height=(3.0, 1.0))
    from torchperiscope.config import load_config
    from torchperiscope.pipeline import simulate_from_config

    tiny = ["scene.resolution=[6, 6]", "photo.resolution=[21, 21]", "simulate.resolution=[12, 12]"]
    tiny += ["simulate.photo_resolution=[21, 21]", "simulate.quadrature=1", "model.quadrature=1"]
    configs = Path(__file__).resolve().parents[1] / "configs"
    sims = [
        simulate_from_config(load_config(configs / "ambient.yaml", [*tiny, *extra]))[0]
        for extra in ([], ["simulate.lamp_distance=[2, 4]", "simulate.lamp_height=[5, 6]"])
    ]
    assert sims[0].meta["lamp_distance"] == (0.3, 1.5) and sims[1].meta["lamp_distance"] == (2.0, 4.0)
    assert sims[0].meta["lamp_height"] == (-1.0, 2.0) and sims[1].meta["lamp_height"] == (5.0, 6.0)
    assert not torch.equal(sims[0].ambient, sims[1].ambient)


def test_simulation_hits_sbr_and_snr_and_converges_to_the_model():
    g = d11((9, 11), (21, 21))
    gt = builtin_scene("shapes", (18, 22))[None]
    p = pose(0.5, 0.57, 0.3)
    sim = simulate_photo(
        gt,
        g,
        card(0.05),
        p,
        photo_resolution=(63, 63),
        quadrature=4,
        snr_db=40,
        sbr=0.5,
        generator=torch.Generator().manual_seed(1),
    )
    sbr = sim.clean.mean() / sim.ambient.mean()
    assert abs(float(sbr) - 0.5) < 1e-9
    noise = sim.photo - sim.clean - sim.ambient
    snr = 10 * torch.log10((sim.clean**2).mean() / (noise**2).mean())
    assert abs(float(snr) - 40) < 0.3  # the signal's SNR: the ambient light does not change the camera
    # the finer model differs from the coarse one, but by little: not an inverse crime, not a different world
    coarse = render(area_resample(gt, (9, 11)), g, card(0.05), p, quadrature=1)
    rel = float((coarse - sim.clean).norm() / sim.clean.norm())
    assert 1e-4 < rel < 0.05
    # and it converges: more sources and pixels change the photo less and less
    fine2 = simulate_photo(gt, g, card(0.05), p, photo_resolution=(126, 126), quadrature=8, snr_db=None).clean
    assert float((fine2 - sim.clean).norm() / fine2.norm()) < rel


def test_bin_photo_integer_and_fractional():
    x = torch.arange(36.0).reshape(1, 1, 6, 6)
    torch.testing.assert_close(bin_photo(x, (3, 3)), torch.nn.functional.avg_pool2d(x, 2))
    assert bin_photo(x, (4, 4)).shape == (1, 1, 4, 4)


def test_ambient_frame_is_the_ambient_light_with_its_own_noise():
    g = d11((9, 11), (21, 21))
    gt = builtin_scene("shapes", (18, 22))[None]
    kw = dict(photo_resolution=(63, 63), quadrature=2, snr_db=40, sbr=1.0)
    p = pose(0.5, 0.57, 0.3)
    plain = simulate_photo(gt, g, card(0.05), p, generator=torch.Generator().manual_seed(3), **kw)
    gen = torch.Generator().manual_seed(3)
    sim = simulate_photo(gt, g, card(0.05), p, generator=gen, ambient_frame=True, **kw)
    assert plain.ambient_frame is None
    torch.testing.assert_close(sim.photo, plain.photo, rtol=0, atol=0)  # the frame's noise comes after
    n1, n2 = sim.photo - sim.clean - sim.ambient, sim.ambient_frame - sim.ambient
    assert abs(float(n2.std()) / sim.sigma - 1) < 0.05  # the same camera: the same read noise
    assert abs(float((n1 * n2).mean()) / sim.sigma**2) < 0.05  # independent of the photo's
    assert sim.meta["ambient_frame"] and not plain.meta["ambient_frame"]
    # lamps 5 % dimmer in the frame: the same noise draws, the frame's light 0.95 x the photo's
    dim = simulate_photo(gt, g, card(0.05), p, generator=torch.Generator().manual_seed(3),
                         ambient_frame=True, frame_drift=0.05, **kw)
    torch.testing.assert_close(dim.photo, sim.photo, rtol=0, atol=0)
    torch.testing.assert_close(dim.ambient_frame - 0.95 * sim.ambient, n2, rtol=0, atol=1e-12)
    assert dim.meta["frame_drift"] == 0.05
    with pytest.raises(PeriscopeError, match=r"frame_drift: expected a fraction in \(-1, 1\)"):
        simulate_photo(gt, g, card(0.05), p, ambient_frame=True, frame_drift=1.0, **kw)
    # the mean of 4 exposures: half the noise sd, read and shot noise alike
    for extra in ({}, {"poisson_peak": 1e4}):
        one, four = (
            simulate_photo(gt, g, card(0.05), p, generator=torch.Generator().manual_seed(5),
                           ambient_frame=True, frame_exposures=n, **{**kw, **extra})
            for n in (1, 4)
        )
        ratio = float((four.ambient_frame - four.ambient).std() / (one.ambient_frame - one.ambient).std())
        assert abs(ratio - 0.5) < 0.05, (extra, ratio)
    with pytest.raises(PeriscopeError, match="frame_exposures: expected an integer >= 1, got 0"):
        simulate_photo(gt, g, card(0.05), p, ambient_frame=True, frame_exposures=0, **kw)


def test_lamps_behind_the_occluder_cast_its_shadow():
    """A lamp 0.73 m from the wall, straight behind a fronto-parallel 5 cm card 0.46 m from it,
    shadows a square magnified (D - y_lamp) / (y_card - y_lamp) times; a lamp nearer the wall than
    the card, or photos simulated with lamp_shadows=False, are not shadowed."""
    from torchperiscope.simulate import _lamp_visibility
    from torchperiscope.visibility import project

    g = d11((9, 11), (63, 61))
    xs, zs = g.wall.grid()
    span = (float(xs[-1] - xs[0]), float(zs[0] - zs[-1]))
    centre = (0.7396, 0.57, 0.2666)
    p = pose(centre[0] - 0.025, 0.57, centre[2] - 0.025)
    y_lamp = 0.30
    lx = torch.tensor([[(centre[0] - float(xs[0])) / span[0]] * 2], dtype=torch.float64)
    lz = torch.tensor([[(centre[2] - float(zs[-1])) / span[1]] * 2], dtype=torch.float64)
    ld = torch.tensor([[(1.03 - y_lamp) / span[0], 0.2]], dtype=torch.float64)
    vis = _lamp_visibility((g, card(0.05), p), lx, lz, ld, (63, 61))
    t = (1.03 - y_lamp) / (0.57 - y_lamp)
    fov = (0.9582 - 0.521) * (0.4852 - 0.048)
    assert abs(float(1 - vis[0, 0].mean()) / ((0.05 * t) ** 2 / fov) - 1) < 0.01
    assert bool((vis[0, 1] == 1).all())
    # the projection from an off-plane source lies on the line through the source and the vertex
    src = torch.tensor([0.6, y_lamp, 0.1], dtype=torch.float64)
    v = torch.tensor([[0.7, 0.57, 0.3]], dtype=torch.float64)
    k = (1.03 - y_lamp) / (0.57 - y_lamp)
    line = torch.stack([src[0] + k * (v[0, 0] - src[0]), src[2] + k * (v[0, 2] - src[2])])
    torch.testing.assert_close(project(v, src, 1.03)[0], line)
    # simulate_photo's lamps (its first random draws): layout 20 has a lamp behind this card
    gt = builtin_scene("shapes", (18, 22))[None]
    kw = dict(photo_resolution=(63, 61), quadrature=2, snr_db=None, sbr=1.0)
    on = simulate_photo(gt, g, card(0.05), p, generator=torch.Generator().manual_seed(20), **kw)
    gen = torch.Generator().manual_seed(20)
    off = simulate_photo(gt, g, card(0.05), p, generator=gen, lamp_shadows=False, **kw)
    level = on.clean.mean() / 1.0
    def field(**kw):
        return level * ambient_field((1, 3, 63, 61), torch.Generator().manual_seed(20), **kw)

    torch.testing.assert_close(on.ambient, field(shadows=(g, card(0.05), p)))
    torch.testing.assert_close(off.ambient, field())
    assert float((on.ambient - off.ambient).abs().max() / level) > 0.05
    assert on.meta["lamp_shadows"] and not off.meta["lamp_shadows"]


def test_vignetting_is_cos4_and_the_flat_frame_measures_it():
    """cos^4 of the angle from the camera axis (1 on the axis, (d^2 / (d^2 + r^2))^2 at a corner of
    the D11 field of view); the simulated photo carries it and its flat frame (16 exposures at the
    photo's SNR) measures it to its noise."""
    g = d11((10, 10), (32, 32))
    v = vignetting(g, 1.5)
    r2 = 2 * (0.4372 / 2 - 0.4372 / 64) ** 2  # a corner pixel's centre
    assert abs(float(v[0, 0]) - (1.5**2 / (1.5**2 + r2)) ** 2) < 1e-12
    assert abs(float(v.max()) - 1) < 1e-4 and torch.allclose(v, v.flip(0)) and torch.allclose(v, v.flip(1))
    scene = builtin_scene("shapes", (10, 10))[None]
    kw = dict(photo_resolution=(64, 64), quadrature=2, generator=None)
    plain = simulate_photo(scene, g, card(0.05), pose(0.52, 0.57, 0.30), snr_db=None, **kw)
    sim = simulate_photo(
        scene, g, card(0.05), pose(0.52, 0.57, 0.30), snr_db=45, vignetting_distance=1.5, flat_frame=True,
        **{**kw, "generator": torch.Generator().manual_seed(1)},
    )
    torch.testing.assert_close(sim.clean, plain.clean * v)
    assert float((sim.flat_frame[0] - v).std()) < 2 * 10 ** (-45 / 20) / 4
    with pytest.raises(PeriscopeError, match="vignetting: expected a finite number > 0"):
        vignetting(g, 0.0)



def test_bad_input_is_refused():
    """Bad settings raise a PeriscopeError naming the argument instead of a NaN photo, a misleading
    message or a crash deep inside torch."""
    g = d11((9, 11), (21, 21))
    gt = builtin_scene("shapes", (9, 11))[None]
    kw = dict(photo_resolution=(21, 21), quadrature=1)
    p = pose(0.5, 0.57, 0.3)
    for snr in (float("nan"), float("-inf")):
        with pytest.raises(PeriscopeError, match="snr_db: expected a finite number"):
            simulate_photo(gt, g, card(0.05), p, snr_db=snr, **kw)
    with pytest.raises(PeriscopeError, match="dtype: expected torch.float32 or .*, got torch.int64"):
        simulate_photo(gt, g, card(0.05), p, dtype=torch.int64, **kw)
    for res in ((-2, 3), (2.5, 3)):
        with pytest.raises(PeriscopeError, match="scene.resolution: expected"):
            builtin_scene("rings", res)
    with pytest.raises(PeriscopeError, match=r"resolution: expected \[rows, columns\] of positive integers"):
        bin_photo(torch.ones(1, 1, 8, 8), (0, 4))
    with pytest.raises(PeriscopeError, match="wall.depth: expected a number, got 'abc'"):
        Wall("abc", (0, 1), (0, 1))
    with pytest.raises(PeriscopeError, match="quadrature: expected a positive integer"):
        grid_quadrature(g.scene, "ab")
    with pytest.raises(PeriscopeError, match="quadrature.points: .*no empty dimension"):
        Quadrature.from_points(torch.zeros(g.N, 0, 3, dtype=torch.float64))
    with pytest.raises(PeriscopeError, match="n_out: expected an integer >= 1"):
        area_matrix(-2, 4)


def test_ambient_lamps_without_an_occluder_or_with_a_list_pose():
    """With no occluder nothing shadows the lamps (the field of lamp_shadows=False); a list pose is
    the same pose as a tensor."""
    g = d11((9, 11), (21, 21))
    gt = builtin_scene("shapes", (9, 11))[None]
    kw = dict(photo_resolution=(21, 21), quadrature=1, snr_db=None, sbr=1.0)
    def seed():
        return torch.Generator().manual_seed(20)  # layout 20 has a lamp behind the card

    free = simulate_photo(gt, g, None, None, generator=seed(), **kw)
    torch.testing.assert_close(free.ambient, free.clean.mean() * ambient_field((1, 3, 21, 21), seed()))
    p = [[0.7, 0.57, 0.25]]
    listed = simulate_photo(gt, g, card(0.05), p, generator=seed(), **kw)
    tensor = simulate_photo(gt, g, card(0.05), torch.tensor(p), generator=seed(), **kw)
    torch.testing.assert_close(listed.photo, tensor.photo)
    unshadowed = listed.clean.mean() * ambient_field((1, 3, 21, 21), seed())
    assert float((listed.ambient - unshadowed).abs().max() / listed.clean.mean()) > 0.05
