"""Occluder localization (eq. 10) and joint refinement: accuracy on a finer simulation than the
model (not an inverse crime), gradients against finite differences, batching, bad input."""

import math
import warnings

import pytest
import torch
from _setups import d11, pose

from torchperiscope._checks import PeriscopeError
from torchperiscope.geometry import Geometry, ScenePlane, Wall
from torchperiscope.localization import (
    OccluderLocalizer,
    SearchStage,
    _first_equal,
    _local_maxima,
    emitter_scores,
    localization_score,
    localize,
    refine,
    refinement_objective,
    shift_neighbours,
)
from torchperiscope.occluders import card, chair, from_polygons
from torchperiscope.simulate import builtin_scene, simulate_photo
from torchperiscope.transport import render

TRUTH = (0.52, 0.57, 0.30)  # the paper's Table 1 card


@pytest.fixture(scope="module")
def photo():
    """The Table 1 card in the D11 geometry: a 40 x 40 truth rendered with 4 x 4 sources per pixel
    on a 252^2 wall binned to 126^2, 45 dB (the model uses 2 x 2 sources on 16^2 - 32^2 scenes)."""
    g = d11((20, 20), (126, 126))
    return g, _card_photo(g, 40, 252, 4)


def _card_photo(g, truth: int, fine: int, sources: int) -> torch.Tensor:
    """Table 1's card in ``g``: a ``truth``^2 shapes scene, ``sources``^2 per pixel, a ``fine``^2
    wall binned to ``g``'s, 45 dB (seed 0)."""
    return simulate_photo(
        builtin_scene("shapes", (truth, truth))[None],
        g,
        card(0.05),
        pose(*TRUTH),
        photo_resolution=(fine, fine),
        quadrature=sources,
        snr_db=45,
        generator=torch.Generator().manual_seed(0),
    ).photo


def _err_mm(p, truth=TRUTH):
    return float((p[..., :3] - torch.tensor(truth, dtype=torch.float64)).norm(dim=-1).max()) * 1e3


@pytest.mark.slow
def test_chair_is_localized_and_refined_on_a_finer_simulation():
    """The Chair setup (configs/chair.yaml) with a uniformly lit LCD: an 8 x 8 truth rendered with
    4 x 4 sources per pixel on a 128^2 wall (hard) binned to 32^2, 45 dB, the LCD emitter profile;
    the model uses 2 x 2 sources, 8^2 scenes, soft pixel-integrated shadows. The sharp cheap search
    in a box whose centre is 5 mm off, then refinement at 32^2, land within a few mm (measured:
    11.5 mm localized, 1.3 mm refined; ~40 s on one core)."""
    g = Geometry(
        ScenePlane((0.021, 0.429), (0.136, 0.4445), (8, 8)),
        Wall(1.03, (0.543, 0.944), (0.064, 0.465), (32, 32)),
    )
    truth = (0.52, 0.60, 0.23)
    sim = simulate_photo(
        torch.ones(1, 3, 8, 8, dtype=torch.float64),
        g,
        chair(),
        pose(*truth),
        photo_resolution=(128, 128),
        quadrature=4,
        emitter=(1, 18),
        snr_db=45,
        generator=torch.Generator().manual_seed(0),
    )
    kw = dict(emitter=(1, 18), quadrature=2)
    box = dict(x=[0.495, 0.535], y=[0.56, 0.64], z=[0.21, 0.25])
    loc = localize(
        sim.photo,
        g,
        chair(),
        box,
        grid=(5, 5, 9),  # 10, 20, 5 mm: the chair's basin is narrow in z
        widths=(0.25, 0.25),
        scene_resolution=(8, 8),
        wall_resolution=(16, 16),
        **kw,
    )
    assert _err_mm(loc.position, truth) < 20.0
    ref = refine(
        sim.photo,
        g,
        chair(),
        loc.position,
        model_scene=(8, 8),
        model_wall=(32, 32),
        widths=(0.25, 0.1),
        iterations=(6, 6),
        **kw,
    )
    assert _err_mm(ref.position, truth) < 3.0


def test_localize_finds_the_card_from_an_offset_box(photo):
    g, y = photo
    box = dict(x=[0.485, 0.545], y=[0.555, 0.615], z=[0.28, 0.34])  # centre 15, 15, 10 mm off the truth
    res = localize(y, g, card(0.05), box, grid=(5, 5, 5), widths=(3.0, 1.5, 0.75))
    assert _err_mm(res.position) < 10.0  # measured 5.4 mm with a 15 mm first grid on the 16^2 x 32^2 model
    assert bool(res.reliable.all()) and float(res.contrast.min()) > 100
    assert res.score_map.shape == (1, 5, 5) and res.score_volume.shape == (1, 5, 5, 5)
    assert [len(a) for a in res.score_axes] == [5, 5, 5] and len(res.stages) == 3


def test_local_maxima_are_ranked_then_the_best_other_points():
    v = torch.zeros(2, 3, 3, 3, dtype=torch.float64)
    v[0, 0, 0, 0], v[0, 2, 2, 2], v[0, 1, 1, 1] = 5.0, 3.0, 1.0  # two maxima; the centre is not one
    v[1] = torch.arange(27.0).reshape(3, 3, 3)  # one maximum, in the far corner
    v[1, 0, 0, 0] = -math.inf  # no shadow there: never a candidate
    assert _local_maxima(v, 3).tolist() == [[0, 26, 13], [26, 25, 24]]
    assert _local_maxima(v, 40).shape == (2, 27)  # at most every point


def test_candidates_that_reach_one_point_are_scored_once():
    """``_first_equal``: within each photo's block of candidates, a row holding an earlier row's
    point points to that row (the later stages score it once and copy it), never across photos."""
    pts = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0], [2, 0, 0], [2, 0, 0]], dtype=float)
    assert _first_equal(pts, 3).tolist() == [0, 1, 0, 3, 4, 4]
    assert _first_equal(pts, 1).tolist() == list(range(6))


def test_a_beam_follows_the_first_grids_best_maxima(photo):
    """``beam``: the later stages follow each photo's best first-grid local maxima; the first is the
    single search's own (the global best grid point is a local maximum), so its end is that search's
    estimate to the bit, and the winner scores at least as well. Batched: each photo its own."""
    g, y = photo
    box = dict(x=[0.44, 0.60], y=[0.49, 0.65], z=[0.22, 0.38])  # a 16 cm box, the truth 2 cm off its centre
    kw = dict(grid=(5, 5, 5), widths=(3.0, 1.5, 0.75))
    one = localize(y, g, card(0.05), box, **kw)
    two = localize(torch.cat([y, y]), g, card(0.05), box, beam=2, **kw)
    assert one.candidates is None and two.candidates.shape == (2, 2, 3)
    assert torch.allclose(two.candidates[0, 0], one.position[0], rtol=0, atol=1e-9)  # batched BLAS
    assert torch.allclose(two.candidates[0], two.candidates[1], rtol=0, atol=1e-9)
    best = two.candidate_scores.argmax(1)
    assert torch.equal(two.position, two.candidates[torch.arange(2), best])
    assert torch.equal(two.score, two.candidate_scores.amax(1))
    assert bool((two.score >= one.score[0] - 1e-6).all())
    assert two.stages[-1]["best"].shape == (2, 3) and two.stages[0]["box"].shape == (2, 3, 2)
    assert torch.equal(two.stages[0]["best"], one.stages[0]["best"].expand(2, 3))  # the best grid point
    assert _err_mm(two.position) < 10.0
    with pytest.raises(PeriscopeError, match="beam"):
        localize(y, g, card(0.05), box, beam=0, **kw)


def _lit_room_photo(g, scene: str) -> torch.Tensor:
    """Table 1's card in ``g`` at SBR 1 (three random lamps, seed 0): a 40^2 builtin ``scene``,
    4 x 4 sources per pixel, 45 dB."""
    return simulate_photo(
        builtin_scene(scene, (40, 40))[None],
        g,
        card(0.05),
        pose(*TRUTH),
        quadrature=4,
        snr_db=45,
        sbr=1.0,
        generator=torch.Generator().manual_seed(0),
    ).photo


def test_emitter_scores_pick_the_profile_the_photo_was_rendered_with():
    """``emitter_scores``: the shapes scene rendered with 4 x 4 sources per pixel of a 40^2 truth
    as an LCD (cos^1 x cos^12) and as a Lambertian surface (one photo each, batched, 45 dB, a
    63^2 wall binned from 126^2), scored at the true pose on a 16^2 model: each photo's own
    profile wins, by thousands of log units over the nearest other (measured: 1.2e4 and 1.7e4)."""
    g = d11((16, 16), (63, 63))
    photos = [
        simulate_photo(
            builtin_scene("shapes", (40, 40))[None],
            g,
            card(0.05),
            pose(*TRUTH),
            photo_resolution=(126, 126),
            quadrature=4,
            emitter=e,
            snr_db=45,
            generator=torch.Generator().manual_seed(0),
        ).photo
        for e in ((1.0, 12.0), (0.0, 0.0))
    ]
    emitters = [[0, 0], [1, 6], [1, 12], [1, 18]]
    s = emitter_scores(
        torch.cat(photos), g, card(0.05), pose(*TRUTH).expand(2, 3), emitters, method="profile"
    )
    assert s.shape == (2, 4) and s.argmax(1).tolist() == [2, 0], s
    top2 = s.topk(2, dim=1).values
    assert bool((top2[:, 0] - top2[:, 1] > 3000).all()), s
    for bad in ([[1, -2]], [[1, "x"]], [1, 12], [], [[1, 2, 3]]):
        with pytest.raises(PeriscopeError, match="emitters: expected"):
            emitter_scores(photos[0], g, card(0.05), pose(*TRUTH), bad)
    with pytest.raises(PeriscopeError, match="as emitters"):
        emitter_scores(photos[0], g, card(0.05), pose(*TRUTH), emitters, emitter=(1, 12))
    with pytest.raises(PeriscopeError, match=r"pose: expected shape \(1, P\)"):
        emitter_scores(photos[0], g, card(0.05), pose(*TRUTH).expand(2, 3), emitters)


def test_shift_neighbours_tell_a_scene_lit_to_its_edges_from_a_dark_one():
    """SBR 1 (three lamps) with a degree-6 background projected out: translating the card by one
    patch of the 16^2 model (mapped to the card's depth) casts the shadows of the scene shifted by
    one patch, so only the rectangle's edges tell them apart. The shapes scene (its ground 0.05, a
    fifth of its mean) leaves a neighbour within a few log units (measured -0.5 to 1.6 on 126^2 /
    252^2 photos); the rings scene, lit up to its edges, keeps every neighbour 270 lower or more."""
    g = d11((20, 20), (126, 126))
    gm = g.with_resolution(scene=(16, 16), wall=(63, 63))
    t = pose(*TRUTH)
    worst = {}
    for name in ("shapes", "rings"):
        y = _lit_room_photo(g, name)
        offsets, deficit = shift_neighbours(y, gm, card(0.05), t, method="profile", background=6, width=0.25)
        assert offsets.shape == (1, 8, 3) and deficit.shape == (1, 8)
        step = torch.tensor([0.408 / 16, 0.3085 / 16]) * (1.03 - 0.57) / 1.03  # 11.4, 8.6 mm
        lattice = torch.tensor([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1) if i or j]).double()
        xz = offsets[0][:, [0, 2]] / step  # in lattice steps: each within half a step of its point
        assert float((xz - lattice).abs().max()) <= 0.5 + 1e-6 and float(offsets[0, :, 1].abs().max()) == 0.0
        worst[name] = float(deficit.min())
    assert worst["shapes"] < 10.0 and worst["rings"] > 100.0
    # the lattice of an 8^2 grid, scored on the 16^2 model: twice as far, the same pattern
    coarse, _ = shift_neighbours(
        y, gm, card(0.05), t, lattice=(8, 8), method="profile", background=6, width=0.25
    )
    xz = coarse[0][:, [0, 2]] / (2 * step)
    assert float((xz - lattice).abs().max()) <= 0.5 + 1e-6
    with pytest.raises(PeriscopeError, match=r"lattice: expected \[rows, columns\] of positive integers"):
        shift_neighbours(y, gm, card(0.05), t, lattice=(0, 8))


def test_refine_hops_to_a_better_lattice_neighbour():
    """SBR 1 with a degree-6 background and the shapes scene (dark at its rectangle's edges): from
    a start one scene patch (11.4 mm in x) off the truth the refinement stays on that lattice
    point; with ``hops`` it scores the kept end's lattice neighbours, runs from the better one and
    keeps that end, which scores higher and lies near the truth (measured: 9.7 mm off without, one
    hop to 2.5 mm, 12.2 log units higher)."""
    g = d11((20, 20), (126, 126))
    t = pose(*TRUTH)
    y = _lit_room_photo(g, "shapes")
    start = t + torch.tensor([[-0.0114, 0.0, 0.0]], dtype=torch.float64)
    kw = dict(model_scene=(16, 16), model_wall=(63, 63), widths=(0.25,), iterations=6)
    kw.update(method="profile", background=6)
    stay = refine(y, g, card(0.05), start, **kw)
    hop = refine(y, g, card(0.05), start, hops=2, **kw)
    assert stay.hops.tolist() == [0] and hop.hops.tolist() >= [1]
    assert _err_mm(stay.position) > 8.0 and _err_mm(hop.position) < 4.0
    assert float(hop.end_scores.max()) > float(stay.end_scores.max())
    # the trajectory goes on with the hop's run and ends where the kept end is
    steps = hop.history["position"][:, 0]
    assert len(steps) > len(stay.history["position"])
    assert float((steps[-1] - hop.position[0, :3]).abs().max()) < 1e-4
    # the final end's neighbours: none scores higher; without hops, none were scored
    assert hop.neighbour_offsets.shape == (1, 8, 3) and hop.neighbour_deficit.shape == (1, 8)
    assert float(hop.neighbour_deficit.min()) >= 0.0
    assert stay.neighbour_deficit is None and bool(stay.ambiguity.isnan().all())
    with pytest.raises(PeriscopeError, match="hops"):
        refine(y, g, card(0.05), start, hops=-1, **kw)


def test_a_tied_lattice_neighbour_counts_as_ambiguity(photo, monkeypatch):
    """A neighbour of the final end within 3 log units (none higher, so no hop) is a tie as a
    tied end is: ``ambiguity`` is its distance, and refine warns."""
    import torchperiscope.localization as loc

    g, y = photo
    offsets = torch.zeros(1, 8, 3, dtype=torch.float64)
    offsets[0, :, 0] = 0.0114 * torch.arange(1, 9)
    deficit = torch.tensor([[2.0, *[50.0] * 7]], dtype=torch.float64)
    monkeypatch.setattr(loc, "shift_neighbours", lambda *a, **k: (offsets, deficit))
    kw = dict(model_scene=(16, 16), model_wall=(32, 32), widths=(0.5,), iterations=2, hops=1)
    with pytest.warns(UserWarning, match=r"the end and its lattice neighbour .* 11.4 mm apart"):
        res = refine(y, g, card(0.05), pose(*TRUTH), **kw)
    assert res.hops.tolist() == [0] and abs(float(res.ambiguity[0]) - 0.0114) < 1e-9
    torch.testing.assert_close(res.neighbour_deficit, deficit)


def test_refine_recovers_a_perturbed_pose(photo):
    g, y = photo
    start = pose(*TRUTH) + torch.tensor([[0.003, -0.003, 0.002]], dtype=torch.float64)  # 4.7 mm off
    res = refine(
        y, g, card(0.05), start, model_scene=(24, 24), model_wall=(42, 42), widths=(0.5,), iterations=8
    )
    assert _err_mm(res.position) < 0.6 * _err_mm(start)
    loss = res.history["loss"][:, 0]
    assert float(loss[-1]) < float(loss[0])  # the objective went down
    assert res.history["position"].shape == (len(loss), 1, 3)
    assert res.history["width"].dtype == torch.float64 and set(res.history["width"].tolist()) == {0.5}


def test_refine_through_the_box_kernel_recovers_a_perturbed_pose(photo):
    """The same card as two triangles of one surface, so that soft visibility takes the box
    kernel (Green's theorem; piecewise smooth, 2 px at width 0.25) instead of the separable
    logistic strips: refinement from 4.7 mm off ends within 1.4 mm (measured 2026-12-18: 0.7 mm in
    13 evaluations; the card's strips on the same model 3.1 mm, at width 0.5 the box 3.3 mm).
    The general path: about 6 s."""
    g, y = photo
    corners = [[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.05, 0.0, 0.05], [0.0, 0.0, 0.05]]
    halves = from_polygons([corners[:3], [corners[0], corners[2], corners[3]]], groups=[0, 0])
    start = pose(*TRUTH) + torch.tensor([[0.003, -0.003, 0.002]], dtype=torch.float64)  # 4.7 mm off
    kw = dict(model_scene=(24, 24), model_wall=(42, 42), widths=(0.25,), iterations=12)
    res = refine(y, g, halves, start, **kw)
    assert _err_mm(res.position) < 0.3 * _err_mm(start), _err_mm(res.position)
    loss = res.history["loss"][:, 0]
    assert float(loss[-1]) < float(loss[0])


def test_refinement_of_a_batch_equals_refining_each_photo(photo):
    """Photos are refined with their own optimizers: a batch gives each photo's single-run result
    (one shared L-BFGS would couple them through its line search and stopping rule)."""
    g, y = photo
    off = torch.tensor([[0.003, -0.003, 0.002], [-0.002, 0.001, -0.003]], dtype=torch.float64)
    starts = pose(*TRUTH) + off
    kw = dict(model_scene=(12, 12), model_wall=(32, 32), widths=(0.5,), iterations=4)
    noise = torch.randn(y.shape, generator=torch.Generator().manual_seed(3), dtype=y.dtype)
    ys = torch.cat([y, y + 0.02 * y.std() * noise])  # two different photos (cached data must not mix)
    both = refine(ys, g, card(0.05), starts, **kw)
    for i in range(2):
        one = refine(ys[i : i + 1], g, card(0.05), starts[i : i + 1], **kw)
        torch.testing.assert_close(both.position[i], one.position[0], rtol=0, atol=1e-12)
        n = len(one.history["loss"])
        torch.testing.assert_close(both.history["loss"][:n, i], one.history["loss"][:, 0], rtol=0, atol=0)
        assert bool(both.history["loss"][n:, i].isnan().all())  # a shorter run is padded with NaN
    assert both.history["position"].shape == (len(both.history["width"]), 2, 3)


def test_refinement_spread_keeps_the_best_scoring_start(photo):
    """With ``spread`` every start runs the schedule; the kept end is the best-scoring one on the
    last model: from 12 mm off, one start stops 2.8 mm off on this model, seven reach 1.4 mm."""
    g, y = photo
    start = pose(*TRUTH) + torch.tensor([[0.0, 0.0, 0.012]], dtype=torch.float64)
    kw = dict(model_scene=(24, 24), model_wall=(42, 42), widths=(0.5,), iterations=6)
    one = refine(y, g, card(0.05), start, **kw)
    many = refine(y, g, card(0.05), start, spread=0.008, **kw)
    assert many.starts.shape == (1, 7, 3) and many.ends.shape == (1, 7, 3) and many.end_scores.shape == (1, 7)
    torch.testing.assert_close(many.starts[0, 0], start[0])
    k = int(many.chosen[0])
    assert k == int(many.end_scores[0].argmax())
    torch.testing.assert_close(many.position[0], many.ends[0, k])
    # start 0 is the single run
    torch.testing.assert_close(many.ends[0, 0], one.position[0], rtol=0, atol=1e-12)
    assert _err_mm(many.position) < 2.0 < 2.5 < _err_mm(one.position)
    tied = many.end_scores[0] >= many.end_scores[0, k] - 3.0
    far = (many.ends[0][tied] - many.ends[0, k]).norm(dim=1).max()
    torch.testing.assert_close(many.ambiguity[0], far)
    assert bool(one.ambiguity.isnan().all()) and bool(
        one.end_scores.isfinite().all()
    )  # one start: scored, no tie
    with pytest.raises(PeriscopeError, match="spread"):
        refine(y, g, card(0.05), start, spread=-0.003, **kw)


def test_refinement_warns_when_distant_ends_tie(photo):
    """A photo without a shadow (white noise on a constant): ends millimetres apart score within
    3 log units, so the kept pose is reported as ambiguous, not returned silently, and its score
    contrast as too low."""
    g, _ = photo
    gen = torch.Generator().manual_seed(0)
    y = 1 + 0.01 * torch.randn(1, 3, 126, 126, generator=gen, dtype=torch.float64)
    kw = dict(model_scene=(8, 8), model_wall=(21, 21), widths=(0.5,), iterations=3)
    with pytest.warns(UserWarning) as record:
        res = refine(y, g, card(0.05), pose(*TRUTH), spread=0.005, **kw)
    said = " ".join(str(w.message) for w in record)
    assert "does not tell these poses apart" in said and "no usable shadow" in said
    assert float(res.ambiguity[0]) > 2e-3 and float(res.contrast[0]) < 10


@pytest.mark.parametrize(
    "extra",
    [
        {},
        dict(gain=2),
        dict(method="profile", background=2, valid="holes"),
        dict(differencing=True),
        dict(blur=1.3, background=0),
        dict(method="profile", differencing=True, background=1, valid="holes"),
        dict(rotation=(0.03, -0.02, 0.08)),
    ],
    ids=["evidence", "gain", "profile-bg2-mask", "differencing", "blur", "profile-diff-mask", "rotation"],
)
def test_refinement_gradient_matches_finite_differences(photo, extra):
    """Through the soft visibility, the scene fit (the score's closed-form gradient, every data
    transform) and, with ``gain``, the gain's Gauss-Newton step (autograd); with a rotation (the
    general transport) in all six pose components."""
    g, y = photo
    gm = g.with_resolution(scene=(10, 10), wall=(21, 21))
    extra = dict(extra)
    p = pose(0.5213, 0.5688, 0.3021)
    p = torch.cat([p, torch.tensor([extra.pop("rotation", ())], dtype=torch.float64).reshape(1, -1)], 1)
    p.requires_grad_(True)
    kw = dict(width=1.0, quadrature=2, **extra)
    if kw.get("valid") == "holes":
        valid = torch.ones(1, 1, *y.shape[-2:], dtype=torch.bool)
        valid[..., 30:45, 60:90] = False
        valid[..., ::7, ::5] = False
        kw["valid"] = valid
    _assert_pose_gradient(p, y, gm, kw)


def _assert_pose_gradient(p, y, g, kw):
    """The refinement objective's pose gradient at ``p`` against central differences (h = 1 um)."""
    refinement_objective(p, y, g, card(0.05), **kw).sum().backward()
    h = 1e-6
    fd = []
    for i in range(p.shape[1]):
        e = torch.zeros_like(p)
        e[0, i] = h
        with torch.no_grad():
            fp = refinement_objective(p + e, y, g, card(0.05), **kw)
            fm = refinement_objective(p - e, y, g, card(0.05), **kw)
        fd.append(float((fp - fm).sum()) / (2 * h))
    torch.testing.assert_close(
        p.grad[0], torch.tensor(fd, dtype=torch.float64), rtol=1e-4, atol=1e-6 * max(map(abs, fd))
    )


def _blur_matrix(n: int, sigma: float) -> torch.Tensor:
    """(n, n) Gaussian blur, sd ``sigma``, truncated at 3 sd, the interior kernel normalized."""
    r = math.ceil(3 * sigma)
    d = torch.arange(n, dtype=torch.float64)[:, None] - torch.arange(n, dtype=torch.float64)
    k = torch.exp(-0.5 * (d / sigma) ** 2) * (d.abs() <= r)
    return k / torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float64) / sigma) ** 2).sum()


@pytest.mark.parametrize("blur", [0.0, 1.3])
@pytest.mark.parametrize("method", ["evidence", "profile"])
def test_scores_match_their_closed_forms(method, blur):
    """Both scores from a direct solve (no Cholesky): the scene's penalized least squares
    ``RSS = min_f ||P (K y - K A f)||^2 + mu f^T R f`` with the background (blurred like the rest)
    projected out by ``P`` and ``K`` the photo-and-model blur (the identity for ``blur=0``);
    evidence = profile - 1/2 C log det((K A)^T P K A + mu R)."""
    from torchperiscope.operators import polynomial_basis
    from torchperiscope.transport import Transport

    g = d11((4, 5), (12, 11))
    gen = torch.Generator().manual_seed(3)
    y = torch.rand(1, 3, 12, 11, dtype=torch.float64, generator=gen)
    p = pose(0.52, 0.57, 0.30)
    kw = dict(quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    A = Transport(g, card(0.05), **kw).matrix(p)[0]  # (M, N)
    A0 = Transport(g, None, **kw).matrix()[0]
    eye = lambda n: torch.eye(n, dtype=torch.float64)  # noqa: E731
    Kb = torch.kron(_blur_matrix(12, blur), _blur_matrix(11, blur)) if blur else eye(132)
    A, A0 = Kb @ A, Kb @ A0
    B = Kb @ polynomial_basis(12, 11, 1).flatten(1).T  # constant, x, z: (M, 3)
    Pm = torch.eye(132, dtype=torch.float64) - B @ torch.linalg.pinv(B)
    Dz = torch.kron(torch.diff(eye(4), dim=0), eye(5))  # forward differences, Neumann boundary
    Dx = torch.kron(eye(4), torch.diff(eye(5), dim=0))
    R = Dz.T @ Dz + Dx.T @ Dx
    alpha = 0.1
    mu = alpha * (Pm @ A0).square().sum(0).mean() / R.diagonal().mean()
    K = Pm @ A
    m = 132 - 3
    expect = 0.0
    for c in range(3):
        yt = Pm @ Kb @ y[0, c].flatten()
        stacked = torch.cat([K, mu.sqrt() * Dz, mu.sqrt() * Dx])  # ||.||^2 = ||K f - yt||^2 + mu f^T R f
        rhs = torch.cat([yt, torch.zeros(len(Dz) + len(Dx), dtype=torch.float64)])
        f = torch.linalg.lstsq(stacked, rhs[:, None]).solution[:, 0]
        rss = (yt - K @ f).square().sum() + mu * f @ R @ f
        expect = expect - 0.5 * m * torch.log(rss / m)
    if method == "evidence":
        expect = expect - 1.5 * torch.linalg.slogdet(K.T @ K + mu * R).logabsdet
    got = localization_score(
        y, g, card(0.05), p, method=method, background=1, alpha=alpha, width=0.5, blur=blur
    )
    torch.testing.assert_close(got.score[0, 0], expect, rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("method", ["evidence", "profile"])
def test_the_wall_gain_is_one_gauss_newton_step(method):
    """``gain``: the columns ``q_k * (A f0)`` (monomials of degree 1-2 times the scene fit ``f0``
    without a gain, background projected out) join the model with free amplitudes: the score is the
    direct augmented least squares', with ``m`` lowered by their number, and ``ScoreResult.gain``
    holds their amplitudes."""
    from torchperiscope.operators import polynomial_basis
    from torchperiscope.transport import Transport

    g = d11((4, 5), (12, 11))
    gen = torch.Generator().manual_seed(4)
    y = torch.rand(1, 3, 12, 11, dtype=torch.float64, generator=gen)
    p = pose(0.52, 0.57, 0.30)
    kw = dict(quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    A = Transport(g, card(0.05), **kw).matrix(p)[0]
    A0 = Transport(g, None, **kw).matrix()[0]
    B = polynomial_basis(12, 11, 0).flatten(1).T  # the constant background
    Pm = torch.eye(132, dtype=torch.float64) - B @ torch.linalg.pinv(B)
    q = polynomial_basis(12, 11, 2, constant=False).flatten(1)  # (5, M)
    eye = lambda n: torch.eye(n, dtype=torch.float64)  # noqa: E731
    Dz = torch.kron(torch.diff(eye(4), dim=0), eye(5))
    Dx = torch.kron(eye(4), torch.diff(eye(5), dim=0))
    R = Dz.T @ Dz + Dx.T @ Dx
    mu = 0.1 * (Pm @ A0).square().sum(0).mean() / R.diagonal().mean()
    K = Pm @ A
    m = 132 - 1 - 5
    zeros = lambda n, k: torch.zeros(n, k, dtype=torch.float64)  # noqa: E731
    reg = torch.cat([mu.sqrt() * Dz, mu.sqrt() * Dx])
    expect, amplitudes = 0.0, []
    for c in range(3):
        yt = Pm @ y[0, c].flatten()
        rhs = torch.cat([yt, torch.zeros(len(reg), dtype=torch.float64)])[:, None]
        f0 = torch.linalg.lstsq(torch.cat([K, reg]), rhs).solution[:, 0]
        N = Pm @ (q * (A @ f0)).T  # (M, 5)
        design = torch.cat([torch.cat([K, N], 1), torch.cat([reg, zeros(len(reg), 5)], 1)])
        sol = torch.linalg.lstsq(design, rhs).solution[:, 0]
        f, a = sol[:20], sol[20:]
        rss = (yt - K @ f - N @ a).square().sum() + mu * f @ R @ f
        expect = expect - 0.5 * m * torch.log(rss / m)
        amplitudes.append(a)
    if method == "evidence":
        expect = expect - 1.5 * torch.linalg.slogdet(K.T @ K + mu * R).logabsdet
    got = localization_score(y, g, card(0.05), p, method=method, background=0, gain=2, width=0.5)
    torch.testing.assert_close(got.score[0, 0], expect, rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(got.gain[0, 0], torch.stack(amplitudes), rtol=1e-7, atol=1e-10)


def test_the_wall_gain_recovers_vignetting(photo):
    """A photo times a smooth gain (up to 5.5 % across the wall, degree 2): with ``gain=2`` the
    gain fitted at the truth moves by that gain to within a fifth of its amplitude (the one
    Gauss-Newton step is first-order; the fit on the plain photo is not 1 either, the coarse
    model's falloff differs from the finer render's by ~1 %), and no candidate's score moves by more
    than 25 log units; without the gain the truth's score drops by 2000."""
    from torchperiscope.localization import gain_image

    g, y = photo
    gm = g.with_resolution(scene=(16, 16), wall=(32, 32))
    P = torch.tensor([TRUTH, (0.50, 0.55, 0.28), (0.53, 0.60, 0.31)], dtype=torch.float64)
    coef = torch.tensor([-0.02, 0.01, 0.03, -0.01, -0.015], dtype=torch.float64)  # z, z^2, x, xz, x^2
    applied = gain_image(coef, 2, (126, 126), (126, 126))
    plain = localization_score(y, gm, card(0.05), P, gain=2)
    vign = localization_score(y * applied, gm, card(0.05), P, gain=2)
    moved = gain_image(vign.gain[0, 0], 2, (32, 32), (126, 126)) / gain_image(
        plain.gain[0, 0], 2, (32, 32), (126, 126)
    )
    assert float((moved - applied).abs().max()) < 0.2 * float((applied - 1).abs().max())
    assert float((vign.score - plain.score).abs().max()) < 25
    trusted = localization_score(y, gm, card(0.05), P[:1])
    fooled = localization_score(y * applied, gm, card(0.05), P[:1])
    assert float(trusted.score - fooled.score) > 2000
    # the same with differencing and a mask (the gain's columns go through T and the projector)
    valid = torch.ones(1, 1, 126, 126, dtype=torch.bool)
    valid[..., 10:20, 30:50] = False
    kw = dict(differencing=True, valid=valid)
    moved = localization_score(y * applied, gm, card(0.05), P, gain=2, **kw).score
    moved = moved - localization_score(y, gm, card(0.05), P, gain=2, **kw).score
    unmodelled = localization_score(y * applied, gm, card(0.05), P, **kw).score
    unmodelled = unmodelled - localization_score(y, gm, card(0.05), P, **kw).score
    assert float(moved.abs().max()) < 25 and float(unmodelled.abs().min()) > 500


def test_scores_are_batched_over_photos_and_poses(photo):
    g, y = photo
    gm = g.with_resolution(scene=(8, 8), wall=(16, 16))
    P = torch.tensor([TRUTH, (0.50, 0.55, 0.28), (0.54, 0.59, 0.31)], dtype=torch.float64)
    y2 = torch.cat([y, y.flip(-1)])
    both = localization_score(y2, gm, card(0.05), P)
    one = localization_score(y2[1:], gm, card(0.05), P)
    torch.testing.assert_close(both.score[1], one.score[0])
    per_photo = localization_score(y2, gm, card(0.05), P[None].expand(2, -1, -1))
    torch.testing.assert_close(per_photo.score, both.score)
    assert both.score.shape == (2, 3) and both.channel.shape == (2, 3, 3)


def test_nuisance_images_are_projected_out_of_the_score(photo):
    """A wall image added to each channel with any amplitude leaves the score unchanged once it is
    a ``nuisance`` (per photo: a batch of two photos with their own images = each photo alone)."""
    g, y = photo
    gm = g.with_resolution(scene=(8, 8), wall=(16, 16))
    P = torch.tensor([TRUTH, (0.50, 0.55, 0.28)], dtype=torch.float64)
    gen = torch.Generator().manual_seed(5)
    lamps = torch.rand(2, 3, *y.shape[-2:], generator=gen, dtype=torch.float64)
    y2 = torch.cat([y, y.flip(-1)])
    amp = torch.tensor([[0.3, -0.2, 0.5], [1.0, 0.1, -0.4]], dtype=torch.float64)[..., None, None]
    lit = y2 + amp * lamps.mean(1, keepdim=True) * float(y.mean())
    kw = dict(method="profile", background=0, nuisance=lamps.mean(1, keepdim=True))
    clean = localization_score(y2, gm, card(0.05), P, **kw).score
    torch.testing.assert_close(
        localization_score(lit, gm, card(0.05), P, **kw).score, clean, rtol=1e-9, atol=1e-6
    )
    alone = localization_score(y2[1:], gm, card(0.05), P, **{**kw, "nuisance": kw["nuisance"][1:]}).score
    torch.testing.assert_close(clean[1:], alone, rtol=1e-12, atol=1e-9)
    plain = localization_score(lit, gm, card(0.05), P, method="profile", background=0).score
    assert float((plain - clean).abs().max()) > 1.0  # without the nuisance the lamps do change it
    with pytest.raises(PeriscopeError, match="nuisance: expected batch 1 or 2"):
        localization_score(
            y2,
            gm,
            card(0.05),
            P,
            nuisance=lamps[:, None].expand(2, 3, 3, -1, -1).reshape(6, 3, *y.shape[-2:]),
        )


SIGMA_REL = 6e-3  # the lamp photos' noise: the frame's is a few % of the light outside the model


def _lamp_photos(gen, eps, sigma_rel, n):
    """A card photo in D11 (4 x 5 scene, 41 x 37 wall) lit by three lamps at SBR 1 whose light is
    ``1 + eps`` (C,) times an ambient frame's: ``n`` noise draws of (photo - frame, frame)."""
    from torchperiscope.simulate import ambient_field
    from torchperiscope.transport import Transport

    g, p = d11((4, 5), (41, 37)), pose(0.6, 0.57, 0.25)
    A = Transport(g, card(0.05), quadrature=2, visibility="soft", width=0.5, dtype=torch.float64)
    clean = A(0.5 + torch.rand(1, 3, 4, 5, generator=gen, dtype=torch.float64), p)
    lamps = float(clean.mean()) * ambient_field((1, 3, 41, 37), gen)
    sigma = sigma_rel * float(clean.mean())
    out = []
    for _ in range(n):
        noise = sigma * torch.randn(2, 3, 41, 37, generator=gen, dtype=torch.float64)
        frame = lamps + noise[1:]
        out.append((clean + (1 + eps)[:, None, None] * lamps + noise[:1] - frame, frame))
    return g, p, out


def test_a_drift_frame_is_profiled_out_by_errors_in_variables():
    """``frame=``: the lamps' drift since the ambient frame, per channel, profiled out of the score.
    The score is the profile of ``y - eps F`` at the Deming optimum ``eps`` with the residual
    ``2 rss(y - eps F) / (1 + (1 + eps)^2)`` and one more free parameter (checked against the plain
    score, whose ``rss`` is exactly quadratic in eps); over noise draws eps is unbiased where least
    squares on the noisy frame (the plain score's own optimum) is low by a few per cent."""
    gen = torch.Generator().manual_seed(7)
    eps = torch.tensor([0.0, 0.03, -0.1], dtype=torch.float64)
    g, p, draws = _lamp_photos(gen, eps, SIGMA_REL, 32)
    y, F = (torch.cat(v) for v in zip(*draws, strict=True))  # a batch of 32 draws
    kw = dict(method="profile", background=0, width=0.5)
    m = 41 * 37 - 1  # valid pixels minus the constant background

    def rss(e):  # the plain profile score's residual of y - e F, per draw and channel
        s = localization_score(y - e[..., None, None] * F, g, card(0.05), p, **kw).channel[:, 0]
        return m * torch.exp(-2 * s / m)

    got = localization_score(y, g, card(0.05), p, frame=F, **kw)
    e = got.drift[:, 0]  # (32, 3)
    r0, rp, rm = (rss(torch.full((3,), v, dtype=torch.float64)) for v in (0.0, 0.01, -0.01))
    ols = ((rm - rp) / 0.04) / ((rp + rm - 2 * r0) / 2e-4)  # rss(e) = r0 - 2 b e + c e^2: b / c
    best = rss(e) / (1 + (1 + e) ** 2)  # the Deming objective at its optimum ...
    torch.testing.assert_close(
        got.channel[:, 0], -0.5 * (m - 1) * torch.log(2 * best / (m - 1)), rtol=1e-10, atol=1e-8
    )
    for d in (1e-3, -1e-3):  # ... and beside it
        assert bool((rss(e + d) / (1 + (1 + e + d) ** 2) > best).all())
    # sd of one estimate ~0.45 %, of the mean of 32 ~0.08 % (measured bias -0.15 / +0.03 / -0.20 %);
    # least squares 1.5-1.9 % low
    assert bool(((e.mean(0) - eps).abs() < 3e-3).all()), e.mean(0) - eps
    assert bool(((ols.mean(0) - eps) < -0.01).all()), ols.mean(0) - eps
    # the Occam factor does not depend on the data: evidence - profile is the plain score's
    ev = localization_score(y, g, card(0.05), p, frame=F, **{**kw, "method": "evidence"})
    plain = [
        localization_score(y, g, card(0.05), p, **{**kw, "method": k}).score for k in ("evidence", "profile")
    ]
    torch.testing.assert_close(ev.score - got.score, plain[0] - plain[1], rtol=1e-10, atol=1e-8)
    with pytest.raises(PeriscopeError, match="frame: a drift frame is profiled out by the evidence"):
        localization_score(y, g, card(0.05), p, frame=F, method="projection")
    with pytest.raises(PeriscopeError, match="without a wall gain"):
        localization_score(y, g, card(0.05), p, frame=F, gain=2)
    with pytest.raises(PeriscopeError, match=r"frame: expected shape \(\*, 3, 41, 37\)"):
        localization_score(y, g, card(0.05), p, frame=F[:, :2])


def test_the_drift_is_the_bounded_minimizer_of_the_errors_in_variables_objective():
    """``_deming`` against a fine grid on [-DRIFT_MAX, DRIFT_MAX] for noise ratios 1e-15 to 1e8,
    with frames of no residual (c = 0, where the unbounded minimizer ran off to 1e9 and a zero
    frame gave NaN), of a tiny one and with b + c = 0 (the quadratic's leading coefficient 0)."""
    from torchperiscope.localization import DRIFT_MAX, _deming

    gen = torch.Generator().manual_seed(3)
    grid = torch.linspace(-DRIFT_MAX, DRIFT_MAX, 40001, dtype=torch.float64)[:, None]
    for t in (1e-15, 1e-6, 0.25, 1.0, 1e4, 1e8):
        a = 1e-3 + 10 * torch.rand(400, generator=gen, dtype=torch.float64)
        c = 10 * torch.rand(400, generator=gen, dtype=torch.float64)
        c[:50], c[50:100] = 0.0, c[50:100] * 1e-12
        b = (2 * torch.rand(400, generator=gen, dtype=torch.float64) - 1) * (a * c).sqrt()
        b[100:150] = -c[100:150]

        def objective(e, a=a, b=b, c=c, t=t):
            return (a - 2 * b * e + c * e**2) / (1 + t * (1 + e) ** 2)

        eps, rss, scale = _deming(a, b, c, t)
        assert bool(torch.isfinite(rss).all() & (eps.abs() <= DRIFT_MAX).all()), t
        excess = (objective(eps) - objective(grid).amin(0)) / a
        assert float(excess.max()) < 1e-12, (t, float(excess.max()))  # never worse than the grid
        torch.testing.assert_close(rss, (1 + t) * objective(eps), rtol=1e-12, atol=0)
        torch.testing.assert_close(scale, (1 + t) / (1 + t * (1 + eps) ** 2), rtol=1e-12, atol=0)
    # a frame with no light outside the fitted background: the drift ends on its bound, finite
    g, p, draws = _lamp_photos(torch.Generator().manual_seed(7), torch.zeros(3), SIGMA_REL, 1)
    y = draws[0][0]
    got = localization_score(y, g, card(0.05), p, frame=torch.zeros_like(y), method="profile", width=0.5)
    assert bool(torch.isfinite(got.score).all()) and bool((got.drift.abs() == DRIFT_MAX).all())


def test_refine_with_a_drift_frame_recovers_the_drift_and_the_pose(photo):
    """The card photo under three lamps at SBR 1 that were 10 % dimmer in the ambient frame (its own
    45 dB noise): refining photo - frame with the drift profiled out recovers it (measured 9.5 /
    10.3 / 10.5 %) and lands 3.8 mm from the truth, where refining the plain difference ends
    7.7 mm off (16^2 x 63^2 model, 8 iterations from 4.6 mm off)."""
    from torchperiscope.simulate import ambient_field

    g, y = photo
    gen = torch.Generator().manual_seed(4)
    lamps = float(y.mean()) * ambient_field((1, 3, 126, 126), gen)
    noise = float(y.mean()) * 10 ** (-45 / 20) * torch.randn(lamps.shape, generator=gen, dtype=torch.float64)
    frame = lamps / 1.1 + noise
    d = y + lamps - frame
    kw = dict(model_scene=[(16, 16)], model_wall=[(63, 63)], widths=[0.5], iterations=[8])
    start = pose(0.523, 0.567, 0.303)
    drifting = refine(d, g, card(0.05), start, frame=frame, **kw)
    assert bool(((drifting.drift[0] - 0.1).abs() < 0.01).all()), drifting.drift
    assert _err_mm(drifting.position) < 5.0 and _err_mm(refine(d, g, card(0.05), start, **kw).position) > 6.0


def test_the_localizer_module_is_localize_then_refine(photo):
    """``OccluderLocalizer`` (a fixed configuration as an ``nn.Module``) gives what the two calls give."""
    g, y = photo
    box = {"x": (0.47, 0.57), "y": (0.52, 0.62), "z": (0.25, 0.35)}
    lk = dict(grid=(3, 3, 3), widths=(1.5,), scene_resolution=(8, 8), wall_resolution=(16, 16))
    rk = dict(model_scene=[(12, 12)], model_wall=[(32, 32)], widths=[0.5], iterations=[3])
    loc, ref = OccluderLocalizer(g, card(0.05), box, localize_kwargs=lk, refine_kwargs=rk)(y)
    direct = localize(y, g, card(0.05), box, **lk)
    torch.testing.assert_close(loc.position, direct.position)
    torch.testing.assert_close(ref.position, refine(y, g, card(0.05), direct.position, **rk).position)
    assert OccluderLocalizer(g, card(0.05), box, refine=False, localize_kwargs=lk)(y)[1] is None


@pytest.mark.parametrize("method", ["evidence", "profile"])
def test_the_drift_frame_score_gradient_matches_finite_differences(method):
    """The closed-form gradient with the drift profiled out (envelope theorem in eps too)."""
    g, _, draws = _lamp_photos(
        torch.Generator().manual_seed(8), torch.tensor([0.02, 0.0, 0.05]), SIGMA_REL, 1
    )
    (y, frame), p = draws[0], pose(0.603, 0.568, 0.252).requires_grad_(True)
    _assert_pose_gradient(p, y, g, dict(method=method, background=0, width=0.5, frame=frame))


@pytest.mark.parametrize("differencing", [False, True])
def test_the_blurred_data_transform_and_its_adjoint(differencing):
    """``T = [D] W K W`` (mask, blur, mask or differences of valid pixels) and ``T^T``, float64."""
    from torchperiscope.localization import _t, _tT

    gen = torch.Generator().manual_seed(5)
    w = (torch.rand(13, 11, generator=gen, dtype=torch.float64) > 0.2).to(torch.float64)
    X = torch.rand(4, 13, 11, generator=gen, dtype=torch.float64)
    for blur in (0.0, 1.7):
        TX = _t(X, w, differencing, blur)
        Z = torch.rand(TX.shape, generator=gen, dtype=torch.float64)
        lhs, rhs = (TX * Z).sum(), (X.flatten(-2) * _tT(Z, w, differencing, blur)).sum()
        assert abs(float(lhs - rhs)) <= 1e-12 * float(X.norm() * Z.norm())
        moved = X.clone()
        moved[:, w == 0] += 1.0  # invalid pixels take no part
        torch.testing.assert_close(_t(moved, w, differencing, blur), TX, rtol=0, atol=1e-12)


def test_a_blurred_search_finds_the_card_and_its_contrast_ignores_the_blur(photo):
    """The photo and the model blurred alike (sharp shadows, blur sds 3, 1.5, 0.75 model pixels):
    the search lands near the truth (measured 2.1 mm; the soft widths 4, 1.5, 0.75 of the test
    above: 8.1 mm), and the contrast is the unblurred model's (the blurred stage scores its pixels
    as if independent, which would inflate it)."""
    g, y = photo
    box = dict(x=[0.485, 0.545], y=[0.555, 0.615], z=[0.28, 0.34])
    kw = dict(grid=(5, 5, 5), scene_resolution=(16, 16), wall_resolution=(32, 32))
    res = localize(y, g, card(0.05), box, widths=(0.25,) * 3, blur=(3.0, 1.5, 0.75), **kw)
    assert _err_mm(res.position) < 5.0
    assert [st["blur"] for st in res.stages] == [3.0, 1.5, 0.75]
    first = res.stages[0]["best"]
    sharp = localization_score(
        y, g.with_resolution(scene=(16, 16), wall=(32, 32)), card(0.05), first, width=0.25
    )
    torch.testing.assert_close(res.contrast, sharp.score[:, 0] - sharp.free, rtol=1e-12, atol=1e-9)
    with pytest.raises(PeriscopeError, match="blur: expected one sd per width"):
        localize(y, g, card(0.05), box, widths=(0.25, 0.25), blur=(3.0,), **kw)


def test_a_photo_without_shadow_information_warns():
    g = d11((10, 10), (32, 32))
    with pytest.warns(UserWarning, match="no clear occluder shadow"):
        res = localize(
            torch.ones(1, 3, 32, 32, dtype=torch.float64),
            g,
            card(0.05),
            dict(x=[0.47, 0.57], y=[0.52, 0.62], z=[0.25, 0.35]),
            grid=(3, 3, 3),
            widths=(4.0,),
            scene_resolution=(8, 8),
            wall_resolution=(16, 16),
        )
    assert not bool(res.reliable[0]) and float(res.contrast[0]) < 10


def test_refine_warns_without_shadow_information(photo):
    """A constant photo, and a start whose shadow misses the wall: the refined pose scores no better
    than no occluder, and refine says so (the contrast recorded), not a silent pose."""
    g, y = photo
    kw = dict(model_scene=(8, 8), model_wall=(16, 16), widths=(1.0,), iterations=2)
    for y_, start in ((torch.ones_like(y), pose(*TRUTH)), (y, pose(0.52, 0.57, 3.0))):
        with pytest.warns(UserWarning, match="no usable shadow"):
            res = refine(y_, g, card(0.05), start, **kw)
        assert float(res.contrast[0]) < 10
    good = refine(y, g, card(0.05), pose(*TRUTH), **kw)
    assert float(good.contrast[0]) > 100


def test_verbose_progress_goes_to_stderr(photo, capsys):
    g, y = photo
    refine(
        y,
        g,
        card(0.05),
        pose(*TRUTH),
        model_scene=(8, 8),
        model_wall=(16, 16),
        widths=(1.0,),
        iterations=1,
        verbose=True,
    )
    out = capsys.readouterr()
    assert out.out == "" and "refine width 1, scene (8, 8), wall (16, 16):" in out.err
    assert "refine photo 0: 1 start(s), kept 0 at (" in out.err


def test_score_progress_counts_every_candidate_once_per_batch(photo):
    """The ``progress`` callback sees the total before the first batch, then cumulative counts up to
    it, one call per batch; per-photo poses count each photo's candidates; a non-callable is
    refused."""
    g, y = photo
    gm = g.with_resolution(scene=(8, 8), wall=(16, 16))
    P = torch.tensor([[0.5 + 0.01 * i, 0.57, 0.30] for i in range(5)], dtype=torch.float64)
    calls = []
    localization_score(y, gm, card(0.05), P, chunk=2, progress=lambda d, t: calls.append((d, t)))
    assert calls == [(0, 5), (2, 5), (4, 5), (5, 5)]
    calls.clear()
    y2 = torch.cat([y, y])
    localization_score(
        y2, gm, card(0.05), P[None].expand(2, -1, -1), chunk=3, progress=lambda d, t: calls.append((d, t))
    )
    assert calls == [(0, 10), (3, 10), (5, 10), (8, 10), (10, 10)]
    with pytest.raises(PeriscopeError, match="progress: expected a callable"):
        localization_score(y, gm, card(0.05), P, progress=5)


def test_localize_verbose_shows_a_bar_per_stage(photo, capsys):
    g, y = photo
    stages = [SearchStage((3, 3, 3), (8, 8), (16, 16), width=2.0)]
    box = dict(x=(0.50, 0.54), y=(0.55, 0.59), z=(0.28, 0.32))
    localize(y, g, card(0.05), box, stages=stages, verbose=True)
    err = capsys.readouterr().err
    assert "localize stage0" in err and "27/27" in err


def test_a_box_with_shadowless_candidates_in_the_last_grid_still_interpolates():
    """A box far larger than the geometry: the last grid holds candidates whose shadow misses the
    field of view (score -inf), which the sub-grid fit leaves out."""
    g = d11((10, 10), (32, 32))
    y = render(builtin_scene("shapes", (10, 10))[None], g, card(0.05), pose(0.45, 0.57, 0.30), quadrature=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = localize(
            y,
            g,
            card(0.05),
            dict(x=(-10, 10), y=(0.1, 1.0), z=(-10, 10)),
            grid=(5, 5, 5),
            widths=(2.0, 1.0),
            scene_resolution=(8, 8),
            wall_resolution=(16, 16),
        )
    assert bool(torch.isfinite(res.position).all())


def test_a_search_box_without_any_shadow_in_the_fov_is_an_error():
    g = d11((10, 10), (32, 32))
    y = torch.rand(1, 3, 32, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    far = dict(x=[-3.0, -2.9], y=[0.1, 0.2], z=[3.0, 3.1])  # its shadows land far left of the field of view
    with pytest.raises(PeriscopeError, match="no pose in the search box"):
        localize(
            y,
            g,
            card(0.05),
            far,
            grid=(2, 2, 2),
            widths=(4.0,),
            scene_resolution=(8, 8),
            wall_resolution=(16, 16),
        )


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(photo=torch.full((1, 3, 32, 32), float("nan"), dtype=torch.float64)), "photo"),
        (dict(photo=torch.ones(3, 32, 32, dtype=torch.float64)), "photo"),
        (dict(search=dict(x=[0.47, 0.57], y=[0.52, 1.2], z=[0.25, 0.35])), "search.y"),
        (dict(search=dict(x=[0.47, 0.57], z=[0.25, 0.35])), "search"),
        (dict(search=dict(x=[0.57, 0.47], y=[0.52, 0.62], z=[0.25, 0.35])), "search.x"),
        (dict(occluder="card"), "occluder"),
        (dict(method="svd"), "method"),
        (dict(photo=-torch.ones(1, 3, 32, 32, dtype=torch.float64)), "positive mean"),
        (dict(photo=torch.ones(0, 3, 32, 32, dtype=torch.float64)), "no empty dimension"),
        (dict(valid=torch.zeros(1, 1, 32, 32, dtype=torch.bool)), "no valid pixel"),
        (dict(valid=torch.full((1, 1, 32, 32), 0.5)), "0/1 mask"),
        (dict(background=2.5), "background: expected None or a polynomial degree >= 0"),
        (dict(photo=torch.ones(1, 3, 8, 8, dtype=torch.float64)), "binned down, never up"),
    ],
)
def test_bad_input_is_a_clear_error(kwargs, match):
    g = d11((10, 10), (32, 32))
    args = dict(
        photo=torch.ones(1, 3, 32, 32, dtype=torch.float64),
        geometry=g,
        occluder=card(0.05),
        search=dict(x=[0.47, 0.57], y=[0.52, 0.62], z=[0.25, 0.35]),
    )
    extra = {k: v for k, v in kwargs.items() if k not in args}
    args.update({k: v for k, v in kwargs.items() if k in args})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(PeriscopeError, match=match):
            localize(
                **args, grid=(2, 2, 2), stages=[SearchStage((2, 2, 2), (6, 6), (12, 12), 1, 4.0)], **extra
            )


def test_refine_rejects_bad_schedules(photo):
    g, y = photo
    with pytest.raises(PeriscopeError, match="iterations"):
        refine(y, g, card(0.05), pose(*TRUTH), widths=(0.5, 0.25), iterations=(3,))
    with pytest.raises(PeriscopeError, match="model_scene"):
        refine(y, g, card(0.05), pose(*TRUTH), widths=(0.5, 0.25), model_scene=((8, 8), (9, 9), (10, 10)))
    with pytest.raises(PeriscopeError, match="pose"):
        refine(y, g, card(0.05), torch.ones(2, 3, dtype=torch.float64) * 0.5)
    with pytest.raises(PeriscopeError, match="tol"):
        refine(y, g, card(0.05), pose(*TRUTH), tol=float("nan"))


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(grid=(-1, 3, 3)), "grid: expected 3 integers >= 1"),
        (dict(grid=(3, 3)), "grid"),
        (dict(quadrature=0), "quadrature"),
        (dict(width=-1.0), "width"),
        (dict(shrink=0.0), "shrink"),
    ],
)
def test_search_stages_check_their_fields(kw, match):
    with pytest.raises(PeriscopeError, match=match):
        SearchStage(**kw)


def test_gram_function_gradient_and_symmetry():
    from torchperiscope.localization import _Gram

    X = torch.randn(2, 7, 4, dtype=torch.float64, requires_grad=True)
    G = _Gram.apply(X)
    assert torch.equal(G, G.mT)
    assert torch.allclose(G, X.mT @ X, rtol=1e-14, atol=1e-14)
    assert torch.autograd.gradcheck(_Gram.apply, (X,))


def test_default_stages_take_one_model_or_one_per_width():
    from torchperiscope.localization import default_stages

    shared = default_stages((7, 7, 7), (4.0, 1.5), (16, 16), (32, 32))
    assert [(st.grid, st.scene, st.wall, st.width) for st in shared] == [
        ((7, 7, 7), (16, 16), (32, 32), 4.0),
        ((5, 5, 5), (16, 16), (32, 32), 1.5),
    ]
    per = default_stages((7, 7, 7), (4.0, 1.5), (16, 16), ((32, 32), (63, 63)))
    assert [st.wall for st in per] == [(32, 32), (63, 63)] and [st.scene for st in per] == [(16, 16)] * 2
    with pytest.raises(PeriscopeError, match="wall_resolution"):
        default_stages((7, 7, 7), (4.0, 1.5), (16, 16), ((32, 32),) * 3)


def test_a_background_that_absorbs_the_smooth_transport_still_scores():
    """Degree 8 (45 columns) absorbs nearly all of the unoccluded transport's smooth image, so
    ``A^T A - (U^T A)^T (U^T A)`` is rounding error of A^T A (Cholesky failed here before the
    ridge at that rounding level): finite scores, and the shadowing pose still beats none."""
    g = d11((8, 8), (32, 32))
    y = _card_photo(g, 16, 64, 2)
    for method in ("evidence", "profile"):
        res = localization_score(y, g, card(0.05), pose(*TRUTH), method=method, background=8)
        assert bool(torch.isfinite(res.score).all()) and bool(torch.isfinite(res.free).all())
        assert float(res.score[0, 0]) > float(res.free[0])


def test_the_sub_grid_peak_fits_the_best_points_neighbours():
    """The last stage's sub-grid estimate (``_quadratic_peak``): a quadratic score is found
    exactly; a score sharper than the grid (a cone near the grid's face) is not quadratic over the
    whole 5^3 grid, whose fit lands 0.28 and 0.43 steps off (computed here), while the fit of the
    best point's 27 neighbours is within 0.02; a peak beyond the grid's face keeps the face's
    coordinate and fits the other axes on that plane (their quadratic term is otherwise not
    identified, and the rank-deficient fit's answer varied from run to run: 5.5-9.7 mm on Table 1's
    published box, whose face the truth lies on)."""
    from torchperiscope.localization import _grid, _quadratic_peak

    P, _ = _grid([[-2, 2], [-2, 2], [-2, 2]], (5, 5, 5))
    lo, hi, step = P.amin(0), P.amax(0), torch.ones(3, dtype=P.dtype)
    x0 = torch.tensor([0.3, -0.35, 0.2], dtype=P.dtype)
    quad = -(P - x0).square().sum(-1) - 0.3 * (P[:, 0] - x0[0]) * (P[:, 1] - x0[1])
    torch.testing.assert_close(_quadratic_peak(P, quad, lo, hi, step), x0, rtol=0, atol=1e-9)
    for x1, whole in (([1.3, 0.2, -0.4], 0.276), ([1.45, -0.3, 0.3], 0.427)):
        x1 = torch.tensor(x1, dtype=P.dtype)
        cone = -((P - x1).square().sum(-1) + 0.05).sqrt()
        pairs = [(a, b) for a in range(3) for b in range(a, 3)]  # the whole grid's fit, for the record
        Phi = torch.stack(
            [torch.ones(len(P), dtype=P.dtype), *P.unbind(-1), *(P[:, a] * P[:, b] for a, b in pairs)], 1
        )
        c = torch.linalg.lstsq(Phi, cone[:, None]).solution[:, 0]
        H = torch.zeros(3, 3, dtype=P.dtype)
        for v, (a, b) in zip(c[4:], pairs, strict=True):
            H[a, b] += v
            H[b, a] += v
        assert abs(float((torch.linalg.solve(H, -c[1:4]) - x1).norm()) - whole) < 1e-3
        assert float((_quadratic_peak(P, cone, lo, hi, step) - x1).norm()) < 0.02
    x2 = torch.tensor([0.4, 2.3, -0.2], dtype=P.dtype)  # beyond the face y = 2
    face = _quadratic_peak(P, -(P - x2).square().sum(-1), lo, hi, step)
    torch.testing.assert_close(face, torch.tensor([0.4, 2.0, -0.2], dtype=P.dtype), rtol=0, atol=1e-9)
    P2, _ = _grid([[0, 1], [0, 1], [0, 1]], (2, 2, 2))  # no axis with neighbours on both sides
    s2 = torch.arange(8, dtype=P2.dtype)
    assert _quadratic_peak(P2, s2, P2.amin(0), P2.amax(0), step).tolist() == [1.0, 1.0, 1.0]


def test_a_stage_follows_its_best_point_past_its_grid(photo):
    """Pattern search: a later stage whose best point lies on its own grid's face is scored again
    re-centred there (``moves``), so it reaches a peak beyond the previous stage's neighbourhood,
    the one found from a box centred on the truth; without moves it stops at its face. The first
    stage is one point 30 mm off in x; the second's grid spans +-10 mm around it. (The cheap
    16^2-scene model's peak is itself 8.8 mm from the truth.) In a batch only the photos that
    move are scored again, and each photo ends where it ends alone."""
    g, y = photo

    def run(y, x, moves):
        stages = [
            SearchStage((1, 1, 1), (16, 16), (32, 32), width=1.0),
            SearchStage((5, 5, 5), (16, 16), (32, 32), width=1.0, shrink=0.125, moves=moves),
        ]
        return localize(y, g, card(0.05), dict(x=x, y=(0.55, 0.59), z=(0.28, 0.32)), stages=stages)

    peak = run(y, (0.48, 0.56), 2).position[0]
    stuck, moved = run(y, (0.51, 0.59), 0), run(y, (0.51, 0.59), 3)
    assert stuck.stages[1]["moves"].tolist() == [0] and stuck.stages[1]["candidates"] == 125
    assert float(stuck.position[0, 0]) == pytest.approx(0.54)  # the grid's face
    assert 1e3 * float((stuck.position[0] - peak).norm()) > 10.0
    m = int(moved.stages[1]["moves"][0])
    assert m >= 1 and moved.stages[1]["candidates"] == 125 * (1 + m)
    assert 1e3 * float((moved.position[0] - peak).norm()) < 1.0
    # a second photo whose card is at the first stage's point: it does not move
    scene40, g40 = builtin_scene("shapes", (40, 40))[None], d11((40, 40), (126, 126))
    y2 = render(scene40, g40, card(0.05), pose(0.55, 0.57, 0.30), quadrature=2)
    alone = run(y2, (0.51, 0.59), 3)
    assert alone.stages[1]["moves"].tolist() == [0]
    both = run(torch.cat([y, y2]), (0.51, 0.59), 3)
    assert both.stages[1]["moves"].tolist() == [m, 0]
    torch.testing.assert_close(both.position, torch.cat([moved.position, alone.position]), rtol=0, atol=1e-9)
    with pytest.raises(PeriscopeError, match="moves: expected an integer >= 0"):
        SearchStage(moves=-1)
