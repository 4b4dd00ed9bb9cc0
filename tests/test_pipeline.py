"""The main job end to end on a tiny setup: result contract, resuming, bad input through the CLI."""

import json
import shutil
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from _setups import SHARED

from torchperiscope import analysis, pipeline
from torchperiscope._checks import PeriscopeError
from torchperiscope.cli import main
from torchperiscope.config import load_config
from torchperiscope.runner import RunFolder

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY = [
    "scene.resolution=[9, 11]",
    "photo.resolution=[21, 21]",
    "simulate.resolution=[18, 22]",
    "simulate.photo_resolution=[42, 42]",
    "simulate.quadrature=2",
    "model.quadrature=2",
    "occluder.search=null",
    "solver.iterations=60",
    "model.device=cpu",
]


def tiny(out, extra=()):
    return load_config(CONFIGS / "paper_synthetic.yaml", [*TINY, f"output.dir={out}", *extra])


def test_run_writes_the_result_contract(tmp_path):
    res = pipeline.run(tiny(tmp_path / "r"), tmp_path / "r")
    on_disk = json.loads((tmp_path / "r" / "result.json").read_text())
    for key in ("occluder_position", "scene_path", "timings", "metrics", "pose_check"):
        assert key in on_disk and key in res
    scene = np.load(on_disk["scene_path"])
    assert scene.shape == (3, 9, 11) and scene.dtype == np.float32
    assert np.allclose(on_disk["occluder_position"], [0.52, 0.57, 0.30])
    m = on_disk["metrics"]
    assert m["occluder_error_m"] == 0.0 and np.isfinite(m["psnr"]) and -1 <= m["ssim"] <= 1
    assert m["si_psnr"] >= m["psnr"] - 1e-9
    stages = {"photo", "emitter", "localize", "reconstruct", "refine", "evaluate", "report"}
    assert set(on_disk["timings"]) == stages and "emitter_fit" not in on_disk  # no localize.emitter_fit
    assert (tmp_path / "r" / "scene.png").exists() and list((tmp_path / "r" / "figures").glob("*.png"))


def test_interrupted_run_resumes_without_recomputing(tmp_path, monkeypatch):
    import torchperiscope.simulate as sim

    calls = {"n": 0}
    real = sim.simulate_photo

    def counting(*a, **k):
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(sim, "simulate_photo", counting)
    real_stage = pipeline._stage_reconstruct

    def broken(ctx):
        raise KeyboardInterrupt  # as if the user pressed Ctrl-C during the reconstruction

    monkeypatch.setattr(
        pipeline, "_STAGES", [(n, broken if n == "reconstruct" else f, d) for n, f, d in pipeline._STAGES]
    )
    cfg = tiny(tmp_path / "r")
    with pytest.raises(KeyboardInterrupt):
        pipeline.run(cfg, tmp_path / "r")
    assert calls["n"] == 1 and not (tmp_path / "r" / "result.json").exists()
    assert not list((tmp_path / "r" / "stages").glob("reconstruct*"))
    monkeypatch.setattr(
        pipeline, "_STAGES", [(n, real_stage if n == "reconstruct" else f, d) for n, f, d in pipeline._STAGES]
    )
    res = pipeline.run(cfg, tmp_path / "r")
    assert calls["n"] == 1  # the simulated photo was reloaded, not recomputed
    assert res["stages"]["photo"]["skipped"] and not res["stages"]["reconstruct"]["skipped"]
    again = pipeline.run(cfg, tmp_path / "r")
    assert all(s["skipped"] for s in again["stages"].values())


def test_run_folders_are_tied_to_the_source(tmp_path, monkeypatch):
    """A run folder written by other code is recomputed, not resumed with stale stages."""
    cfg = tiny(tmp_path / "run")
    first = pipeline.run(cfg, tmp_path / "run")
    assert first["code"] == pipeline._source_hash() and len(first["code"]) == 64
    assert all(s["skipped"] for s in pipeline.run(cfg, tmp_path / "run")["stages"].values())
    monkeypatch.setattr(pipeline, "_source_hash", lambda: "edited")
    assert not any(s["skipped"] for s in pipeline.run(cfg, tmp_path / "run")["stages"].values())


def test_reconstruct_a_simulated_photo_file(tmp_path):
    cfg = tiny(tmp_path / "r")
    pipeline.simulate(cfg, Path("builtin:shapes"), tmp_path / "photo.npy")
    photo = np.load(tmp_path / "photo.npy")
    assert photo.shape == (21, 21, 3) and photo.dtype == np.float32
    assert (
        main(
            [
                "reconstruct",
                str(tmp_path / "photo.npy"),
                "--config",
                str(CONFIGS / "paper_synthetic.yaml"),
                "--out",
                str(tmp_path / "rec"),
                *sum((["--set", t] for t in TINY), []),
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "rec" / "result.json").read_text())
    assert np.load(res["scene_path"]).shape == (3, 9, 11)
    assert "psnr" not in res["metrics"]  # no ground truth for a photo file


def test_a_published_style_mat_mosaic_reconstructs_as_its_rgb_photo(tmp_path):
    """The simulated photo written as the published data files hold a photo (an RGGB mosaic with
    both G sites equal, ``shutter_speed`` x ``iterations`` = 2): the run gives the scene of the RGB
    file, up to the exposure's factor (orientation and binning of the mosaic as of the model)."""
    import scipy.io

    cfg = tiny(tmp_path / "sim")
    pipeline.simulate(cfg, Path("builtin:shapes"), tmp_path / "photo.npy")
    rgb = np.load(tmp_path / "photo.npy").astype(np.float64)  # (21, 21, 3), row 0 = top of the FOV
    mosaic = np.zeros((42, 42))
    mosaic[0::2, 0::2], mosaic[0::2, 1::2], mosaic[1::2, 0::2], mosaic[1::2, 1::2] = (
        rgb[..., 0],
        rgb[..., 1],
        rgb[..., 1],
        rgb[..., 2],
    )
    scipy.io.savemat(tmp_path / "photo.mat", dict(image=2.0 * mosaic, shutter_speed=1.0, iterations=2.0))
    scenes = []
    for name in ("photo.npy", "photo.mat"):
        res = pipeline.reconstruct(tmp_path / name, cfg, tmp_path / f"run-{name}")
        scenes.append(np.load(res["scene_path"]))
    assert np.allclose(scenes[1], scenes[0], rtol=1e-4, atol=1e-6 * np.abs(scenes[0]).max())


def test_a_measured_photos_truth_is_scaled_to_the_reconstruction(tmp_path):
    """``photo.truth`` in units of its own (x 1000, or the 8-bit sRGB ``ground_truth`` of a
    published-style .mat file): scaled per channel into the photo's units through the model, so the
    metrics do not depend on its scale and come near the simulated run's (the truth in the photo's
    units; measured 16.8 against 17.1 dB, gains 0.91-0.93: the tiny model's own error)."""
    import colour
    import scipy.io

    cfg = tiny(tmp_path / "sim")
    sim = pipeline.run(cfg, tmp_path / "sim")["metrics"]
    pipeline.simulate(cfg, Path("builtin:shapes"), tmp_path / "photo.npy")
    scene = (
        pipeline.load_scene_image("builtin:shapes", (18, 22)).permute(1, 2, 0).numpy()
    )  # the simulated one
    np.save(tmp_path / "one.npy", scene)
    np.save(tmp_path / "kilo.npy", 1000 * scene)
    shown = np.round(255 * colour.cctf_encoding(scene / scene.max(), function="sRGB")).astype(np.uint8)
    mosaic = np.zeros((42, 42), np.uint16)  # the file's photo, not read as the truth
    scipy.io.savemat(tmp_path / "shown.mat", dict(image=mosaic, ground_truth=shown, shutter_speed=0.1))
    got = {}
    for name in ("one.npy", "kilo.npy", "shown.mat"):
        c = replace(cfg, photo=replace(cfg.photo, truth=str(tmp_path / name)))
        got[name] = pipeline.reconstruct(tmp_path / "photo.npy", c, tmp_path / f"run-{name}")["metrics"]
    one, kilo, mat = got["one.npy"], got["kilo.npy"], got["shown.mat"]
    assert np.allclose(np.array(one["truth_gains"]) / np.array(kilo["truth_gains"]), 1000, rtol=1e-5)
    for key in ("psnr", "si_psnr", "ssim"):
        assert (
            abs(one[key] - kilo[key]) < 1e-4
            and abs(one[key] - sim[key]) < 1.0
            and abs(mat[key] - one[key]) < 0.5
        )
    assert one["tikhonov"]["lam"] == kilo["tikhonov"]["lam"] and "truth_gains" not in sim
    with pytest.raises(PeriscopeError, match="photo.truth: a ground-truth image goes with a loaded photo"):
        pipeline.run(replace(cfg, photo=replace(cfg.photo, truth=str(tmp_path / "one.npy"))), tmp_path / "x")


def test_simulate_writes_npy_only(tmp_path):
    with pytest.raises(PeriscopeError, match="written as .npy"):
        pipeline.simulate(tiny(tmp_path), Path("builtin:shapes"), tmp_path / "photo.png")
    assert not (tmp_path / "photo.png").exists()


def test_photo_stage_subtracts_an_ambient_frame(tmp_path):
    """A loaded photo minus its loaded ambient frame, and the simulated equivalent."""
    gen = np.random.default_rng(0)
    signal = gen.random((21, 21, 3)).astype(np.float32)
    dark = (0.5 + gen.random((21, 21, 3))).astype(np.float32)
    np.save(tmp_path / "photo.npy", signal + dark)
    np.save(tmp_path / "dark.npy", dark)
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml",
        [
            *TINY,
            "simulate=null",
            f"photo.path={tmp_path / 'photo.npy'}",
            f"photo.ambient={tmp_path / 'dark.npy'}",
        ],
    )
    out = pipeline._stage_photo({"cfg": cfg})
    np.testing.assert_allclose(out["photo"].permute(1, 2, 0).numpy(), signal, atol=1e-6)
    assert bool(out["valid"].all())
    assert abs(out["meta"]["sbr_measured"] - signal.mean() / dark.mean()) < 1e-5
    np.save(tmp_path / "small.npy", dark[:20])
    bad = replace(cfg, photo=replace(cfg.photo, ambient=str(tmp_path / "small.npy")))
    with pytest.raises(PeriscopeError, match=r"small.npy: resolution \(21, 21\) exceeds"):
        pipeline._stage_photo({"cfg": bad})
    assert "ambient" not in out  # subtracted only, by default
    drifting = replace(cfg, photo=replace(cfg.photo, ambient_drift=True))
    frame = pipeline._stage_photo({"cfg": drifting})["ambient"]  # kept: its drift is estimated
    assert torch.equal(frame, torch.from_numpy(dark).permute(2, 0, 1))
    sim_cfg = tiny(
        tmp_path / "s", ["simulate.sbr=1.0", "simulate.ambient_frame=true", "photo.ambient_drift=true"]
    )
    sim_out = pipeline._stage_photo({"cfg": sim_cfg})
    sim, _, _ = pipeline.simulate_from_config(sim_cfg)
    torch.testing.assert_close(sim_out["photo"], (sim.photo - sim.ambient_frame)[0].float())
    torch.testing.assert_close(sim_out["ambient"], sim.ambient_frame[0].float())
    assert abs(sim_out["meta"]["sbr_measured"] - 1.0) < 0.05


def test_photo_stage_divides_by_a_flat_frame(tmp_path):
    """``photo.flat`` (``reconstruct PHOTO --flat FLAT``): the photo, after its ambient frame, is
    divided by the normalised flat, whose dark pixels become invalid; a simulated run refuses a
    measured flat (it takes simulate.flat_frame)."""
    gen = np.random.default_rng(1)
    signal = gen.random((21, 21, 3)).astype(np.float32)
    dark = (0.5 + gen.random((21, 21, 3))).astype(np.float32)
    zz, xx = np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21), indexing="ij")
    response = (1 - 0.3 * (xx**2 + zz**2))[..., None].astype(np.float32)
    np.save(tmp_path / "photo.npy", (signal + dark) * response)
    np.save(tmp_path / "dark.npy", dark * response)
    flat = 5 * np.repeat(response, 3, axis=2)
    flat[0, 0] = 0  # beyond the image circle
    np.save(tmp_path / "flat.npy", flat)
    paths = [f"photo.path={tmp_path / 'photo.npy'}", f"photo.ambient={tmp_path / 'dark.npy'}"]
    # the flat's one dark pixel stands for a region beyond the image circle: alone, the impulse
    # repair would take it for a dead site (and mend it), so it is off here
    over = [*TINY, "simulate=null", "photo.impulses=null", *paths]
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", over)
    cfg = replace(cfg, photo=replace(cfg.photo, flat=str(tmp_path / "flat.npy")))
    out = pipeline._stage_photo({"cfg": cfg})
    scale = float(response.reshape(-1)[1:].mean())  # the flat's mean over its valid pixels
    got = out["photo"].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got.reshape(-1, 3)[1:], (signal * scale).reshape(-1, 3)[1:], rtol=1e-4)
    assert not bool(out["valid"][0, 0, 0]) and int((~out["valid"]).sum()) == 1
    assert out["meta"]["flat_field"]["invalidated_fraction"] == pytest.approx(1 / 441)
    drifting = pipeline._stage_photo({"cfg": replace(cfg, photo=replace(cfg.photo, ambient_drift=True))})
    frame = drifting["ambient"].permute(1, 2, 0).numpy()  # kept for its drift: through the flat once
    np.testing.assert_allclose(frame.reshape(-1, 3)[1:], (dark * scale).reshape(-1, 3)[1:], rtol=1e-4)
    with pytest.raises(PeriscopeError, match="photo.flat: a measured flat frame goes with a loaded photo"):
        pipeline._stage_photo({"cfg": tiny(tmp_path / "s", [f"photo.flat={tmp_path / 'flat.npy'}"])})


def test_reconstruct_with_an_ambient_frame(tmp_path):
    """``reconstruct PHOTO --ambient FRAME`` subtracts the frame; a simulated run refuses one."""
    cfg = tiny(tmp_path / "r")
    pipeline.simulate(cfg, Path("builtin:shapes"), tmp_path / "photo.npy")
    photo = np.load(tmp_path / "photo.npy")
    frame = np.full_like(photo, 2 * photo.mean())  # ambient light at SBR 0.5
    np.save(tmp_path / "lit.npy", photo + frame)
    np.save(tmp_path / "dark.npy", frame)
    args = ["--config", str(CONFIGS / "paper_synthetic.yaml"), "--out", str(tmp_path / "rec")]
    tiny_set = sum((["--set", t] for t in TINY), [])
    assert (
        main(
            [
                "reconstruct",
                str(tmp_path / "lit.npy"),
                "--ambient",
                str(tmp_path / "dark.npy"),
                *args,
                *tiny_set,
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "rec" / "result.json").read_text())
    meta = res["stages"]["photo"]["values"]["meta"]
    assert abs(meta["sbr_measured"] - 0.5) < 1e-4
    assert (
        main(
            [
                "reconstruct",
                str(tmp_path / "photo.npy"),
                *args[:2],
                "--out",
                str(tmp_path / "plain"),
                *tiny_set,
            ]
        )
        == 0
    )
    plain = np.load(json.loads((tmp_path / "plain" / "result.json").read_text())["scene_path"])
    np.testing.assert_allclose(np.load(res["scene_path"]), plain, rtol=0, atol=1e-4 * np.abs(plain).max())
    with pytest.raises(
        PeriscopeError, match="photo.ambient: a measured ambient frame goes with a loaded photo"
    ):
        pipeline._stage_photo({"cfg": tiny(tmp_path / "s", [f"photo.ambient={tmp_path / 'dark.npy'}"])})


def _bad_inputs(tmp_path):
    dng = SHARED / "data" / "Blackmagic.dng"
    cases = {}
    if dng.exists():
        cut = tmp_path / "cut.dng"
        cut.write_bytes(dng.read_bytes()[:200_000])
        cases["truncated RAW"] = (["reconstruct", str(cut)], "cut.dng")
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
    cases["unreadable image"] = (["reconstruct", str(tmp_path / "junk.png")], "junk.png")
    a = np.ones((21, 21, 3), np.float32)
    a[3, 4, 1] = np.nan
    np.save(tmp_path / "nan.npy", a)
    cases["NaN array"] = (["reconstruct", str(tmp_path / "nan.npy")], "nan.npy")
    np.save(tmp_path / "shape.npy", np.ones((21, 21, 5), np.float32))
    cases["wrong-shape array"] = (["reconstruct", str(tmp_path / "shape.npy")], "shape.npy")
    import tifffile

    tifffile.imwrite(tmp_path / "sat.tif", np.full((42, 42, 3), 65535, np.uint16))
    cases["all-saturated photo"] = (["reconstruct", str(tmp_path / "sat.tif")], "saturated")
    np.save(tmp_path / "huge.npy", np.full((21, 21, 3), 1e20))  # float64: squares overflow float32
    cases["values beyond float32"] = (
        ["reconstruct", str(tmp_path / "huge.npy")],
        "huge.npy: values up to 1e+20",
    )
    cases["unknown key"] = (
        ["run", str(CONFIGS / "paper_synthetic.yaml"), "--set", "solver.lamda=1"],
        "solver.lamda",
    )
    cases["impossible geometry"] = (
        ["run", str(CONFIGS / "paper_synthetic.yaml"), "--set", "occluder.position=[0.5, 1.5, 0.3]"],
        "occluder.position",
    )
    cases["missing mesh file"] = (
        ["run", str(CONFIGS / "paper_synthetic.yaml"), "--set", "occluder.mesh=nope/chair.obj"],
        "chair.obj",
    )
    np.save(tmp_path / "dark.npy", -np.ones((21, 21, 3), np.float32))
    cases["all-negative photo, occluder known"] = (
        ["reconstruct", str(tmp_path / "dark.npy"), "--set", "occluder.search=null"],
        "positive on average",
    )
    cases["photo.path beside a simulate section"] = (
        ["run", str(CONFIGS / "paper_synthetic.yaml"), "--set", f"photo.path={tmp_path / 'nan.npy'}"],
        "photo.path",
    )
    import scipy.io

    scipy.io.savemat(tmp_path / "published.mat", dict(image=np.ones((42, 42), np.uint16), shutter_speed=0.1))
    np.save(tmp_path / "ones.npy", np.ones((21, 21, 3), np.float32))
    cases["a .mat photo without ground_truth as the truth"] = (
        ["reconstruct", str(tmp_path / "ones.npy"), "--truth", str(tmp_path / "published.mat")],
        "has no 'ground_truth'",
    )
    return cases


def test_a_mostly_saturated_photo_is_warned(tmp_path):
    """97 % of the pixels saturated: the run goes on from the rest, and says so."""
    import tifffile

    img = np.full((42, 42, 3), 65535, np.uint16)
    img[:7, :7] = 20000
    tifffile.imwrite(tmp_path / "sat97.tif", img)
    cfg = tiny(tmp_path, [f"photo.path={tmp_path / 'sat97.tif'}", "simulate=null"])
    with pytest.warns(UserWarning, match=r"photo: only 2.0 % of the pixels are valid \(97.2 % of the native"):
        out = pipeline._stage_photo({"cfg": cfg})
    assert out["meta"]["valid_fraction"] == pytest.approx(out["valid"].double().mean().item())


def test_bad_input_gives_one_line_and_no_result(tmp_path, capsys):
    for label, (argv, named) in _bad_inputs(tmp_path).items():
        out = tmp_path / ("out_" + label.replace(" ", "_"))
        if argv[0] == "reconstruct":
            argv = [*argv, "--config", str(CONFIGS / "paper_synthetic.yaml")]
        code = main([*argv, "--out", str(out), *sum((["--set", t] for t in TINY), [])])
        err = capsys.readouterr().err.strip().splitlines()
        assert code != 0, label
        errors = [line for line in err if line.startswith("torchperiscope: error:")]
        assert len(errors) == 1 and err[-1] == errors[0], (label, err)  # progress lines may precede it
        assert named in errors[0], (label, errors[0])
        assert not (out / "result.json").exists(), label
        shutil.rmtree(out, ignore_errors=True)


def test_crb_command_writes_maps(tmp_path):
    cfg = load_config(CONFIGS / "crb.yaml", ["analysis.crb_resolution=[5, 6]", "photo.resolution=[21, 21]"])
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "result.json").write_text("{}")  # a folder of the user's: not written into
    with pytest.raises(PeriscopeError, match="not a torchperiscope run folder"):
        pipeline.crb(cfg, tmp_path / "mine")
    assert (tmp_path / "mine" / "result.json").read_text() == "{}"
    shutil.rmtree(tmp_path / "mine")
    res = pipeline.crb(cfg, tmp_path)
    assert (tmp_path / "crb.png").exists() and (tmp_path / "crb.npz").exists()
    maps = np.load(tmp_path / "crb.npz")
    assert maps["occluded"].shape == (5, 6) and bool(np.all(maps["occluded"] > 0))
    assert res["summary"]


def test_device_cpu_tensors():
    cfg = tiny("unused")
    assert cfg.model.torch_device() == torch.device("cpu")


SMALL_SEARCH = [
    "scene.resolution=[12, 12]",
    "photo.resolution=[63, 63]",
    "simulate.resolution=[40, 40]",
    "simulate.photo_resolution=[126, 126]",
    "simulate.quadrature=4",
    "model.quadrature=2",
    "solver.iterations=60",
    "localize.grid=[5, 5, 5]",
    "refine.widths=[0.5]",
    "refine.scene_resolutions=[[16, 16]]",
    "refine.wall_resolutions=[[32, 32]]",
    "refine.iterations=[4]",
]


def test_run_with_a_drifting_ambient_frame(tmp_path):
    """SBR 1 and an ambient frame whose lamps are 5 % dimmer than the photo's (simulate.frame_drift):
    with ``photo.ambient_drift`` the refinement profiles that drift out of its score (the photo's
    light 1 / 0.95 = 1.053 times the frame's) and the later stages see the photo minus that many
    frames; subtracting the frame as it is leaves 5 % of the lamp light in the photo. (This small
    photo bounds the drift loosely, measured 3.5-4.6 %: the estimate's accuracy is tested in
    test_localization.py.)"""
    extra = ["simulate.sbr=1.0", "simulate.ambient_frame=true", "simulate.frame_drift=0.05"]
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml",
        [*SMALL_SEARCH, *extra, "photo.ambient_drift=true", f"output.dir={tmp_path / 'r'}"],
    )
    with warnings.catch_warnings(record=True) as caught:  # the estimate 9 mm off
        warnings.simplefilter("always")
        res = pipeline.run(cfg, tmp_path / "r")
    # against the noise and this small model's own error (1.4-1.8e-3 of the RMS) the corrected
    # photo's gain is not worth a warning (p 4e-4, 1.9 %); the stale photo's is (below)
    assert not any("photometry: a smooth wall gain" in str(w.message) for w in caught)
    eps = res["refinement"]["ambient_drift"]
    assert len(eps) == 3 and np.allclose(eps, 1 / 0.95 - 1, atol=0.025)
    assert res["localization"]["reliable"] and np.isfinite(res["metrics"]["tikhonov"]["psnr"])
    with pytest.warns(UserWarning, match="photometry: a smooth wall gain"):
        stale = pipeline.run(replace(cfg, photo=replace(cfg.photo, ambient_drift=False)), tmp_path / "p")
    assert "ambient_drift" not in stale["refinement"]
    assert stale["metrics"]["occluder_error_m"] > res["metrics"]["occluder_error_m"] + 1e-3  # 12.6 vs 9.1 mm
    assert res["metrics"]["psnr"] > stale["metrics"]["psnr"]
    # the evaluation saw the corrected photo: far less smooth residual (p 4e-4 against 4e-16)
    assert res["pose_crb"]["gain_test"]["p_value"] > 1e6 * stale["pose_crb"]["gain_test"]["p_value"]


def test_a_known_pose_scores_the_drift_with_the_frames_noise(tmp_path, monkeypatch):
    """No search (the pose known) and ``photo.ambient_drift``: the drift is scored at that pose,
    with ``photo.ambient_exposures`` = 4 frames averaged (noise variance 1/4 of the photo's), and
    the reconstruction sees the photo minus the drift times the frame."""
    from torchperiscope import localization

    extra = ["simulate.sbr=1.0", "simulate.ambient_frame=true", "simulate.frame_drift=0.05"]
    cfg = tiny(tmp_path, [*extra, "photo.ambient_drift=true", "photo.ambient_exposures=4"])
    ctx = {"cfg": cfg}
    ctx["photo"] = pipeline._stage_photo(ctx)
    seen, real = [], localization.localization_score
    monkeypatch.setattr(localization, "localization_score", lambda *a, **k: seen.append(k) or real(*a, **k))
    ctx["localize"] = pipeline._stage_localize(ctx)
    eps = ctx["localize"]["ambient_drift"]
    assert [k["frame_noise"] for k in seen] == [0.25] and len(eps) == 3
    expect = ctx["photo"]["photo"] - torch.tensor(eps)[:, None, None] * ctx["photo"]["ambient"]
    torch.testing.assert_close(pipeline._photo(ctx, "localize"), expect)
    with pytest.raises(PeriscopeError, match="photo.ambient_exposures: expected an integer >= 1"):
        tiny(tmp_path, ["photo.ambient_exposures=0"])
    # a search without refinement: the drift is scored at the search's estimate (the search faked)
    from types import SimpleNamespace

    box = "occluder.search={x: [0.45, 0.57], y: [0.50, 0.62], z: [0.25, 0.37]}"
    cfg = tiny(tmp_path, [*extra, "photo.ambient_drift=true", "refine.enabled=false", box])
    ctx = {"cfg": cfg, "photo": pipeline._stage_photo({"cfg": cfg})}
    found = SimpleNamespace(
        position=torch.tensor([cfg.simulate.position or cfg.occluder.position], dtype=torch.float64),
        contrast=torch.tensor([50.0]),
        reliable=torch.tensor([True]),
        stages=[],
        timings={},
        score_map=torch.zeros(1, 2, 2, 2),
        score_axes=[[0.0, 1.0]] * 3,
        candidates=None,  # localize.beam 1
        candidate_scores=None,
    )
    monkeypatch.setattr(localization, "localize", lambda *a, **k: found)
    seen.clear()
    ctx["localize"] = pipeline._stage_localize(ctx)
    assert len(seen) == 1 and len(ctx["localize"]["ambient_drift"]) == 3
    assert (
        pipeline._stage_refine({**ctx, "reconstruct": {"scene": None}})["ambient_drift"]
        == (ctx["localize"]["ambient_drift"])
    )


def test_run_localizes_and_refines_when_a_search_box_is_given(tmp_path):
    """Search box -> localize -> refine: the estimate, its score contrast, per-stage positions and the
    score map land in result.json and the figures (a small photo: coarse accuracy only); its
    photometry is right, so ``localize.gain_fallback`` keeps the trusted run."""
    extra = ["localize.gain_fallback=2", f"output.dir={tmp_path / 'r'}"]
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra])
    RunFolder(tmp_path / "r").prepare()
    stale = RunFolder(tmp_path / "r" / "gain")  # an earlier config's fallback run: removed
    stale.prepare()
    res = json.loads(json.dumps(pipeline.run(cfg, tmp_path / "r"), default=str))
    assert not stale.root.exists()
    loc = res["localization"]
    assert loc["localized"] and loc["reliable"] and loc["score_contrast"] > 10
    assert len(loc["stage_positions"]) == 3 and res["refinement"]["refined"]
    assert res["refinement"]["hops"] == 0 and "candidates" not in loc  # refine.hops 0, localize.beam 1
    assert res["metrics"]["localization_error_m"] < 0.015 and res["metrics"]["occluder_error_m"] < 0.015
    assert {f"report-figure_{k}.png" for k in ("score_map", "refine", "refine_pose")} <= {
        p.name for p in (tmp_path / "r" / "figures").iterdir()
    }
    # the pose's Cramér–Rao bound on the refinement's model, the noise estimated from the photo
    crb = res["pose_crb"]
    assert crb["model"] == {"scene": [16, 16], "wall": [32, 32], "background": 0, "gain": None, "width": 0.5}
    sigma = pipeline.simulate_from_config(cfg)[0].sigma
    assert np.allclose(crb["noise_sigma_photo"], sigma, rtol=0.1)
    assert crb["noise_sigma_model"] == pytest.approx(
        np.sqrt(np.mean(np.square(crb["noise_sigma_photo"]))) * 32 / 63
    )
    assert all(0 < v < 0.005 for v in crb["std_m"]) and "warning" not in crb
    # the model explains the photo down to the noise (the MAD estimate runs ~15 % high on this
    # small 63^2 photo, hence below 1)
    assert all(0.5 < v < 1.5 for v in crb["fit_chi2"]) and "fit_warning" not in crb
    assert crb["gain_test"]["p_value"] > 1e-4 and "photometry_warning" not in crb
    assert max(crb["gain_test"]["range"]) < 0.03 and "photometry_fallback" not in res
    assert not (tmp_path / "r" / "gain").exists()


def test_vignetting_is_divided_out_by_a_flat_frame_or_fitted_as_a_wall_gain(tmp_path):
    """A camera 0.8 m from the wall (cos^4 vignetting to 0.76 in the corners): trusted, the
    photometry moves the estimate by centimetres (measured: 120 mm); its flat frame
    (simulate.flat_frame, as photo.flat) brings it back (2.8 mm); with ``localize.gain_fallback``
    the run's gain test rejects the trusted photometry and the run is repeated with a free
    degree-2 wall gain (``pipeline.with_gain``: ``refine.max_step`` 0.04), which bounds the damage
    (53 mm, the estimate on the search box's far face in y: without the falloff's information this
    coarse model's depth is biased; 45 mm until 2026-12-18's local sub-grid fit, whose peak stays
    within one grid step of the best point where the whole-grid quadratic pulled 7.5 mm inward by
    extrapolation; 24 mm with the product-of-edges coverage and a first search width of 4 px,
    before the strip coverage) and whose fit sees the falloff (the scene takes part of it:
    0.68-0.70 for 0.76 here; 0.66 when the divided gain multiplied the scene's light only)."""
    from torchperiscope.simulate import vignetting

    base = [*SMALL_SEARCH, "simulate.vignetting=0.8"]
    runs = {}
    setups = {"trusted": ["localize.gain_fallback=2"], "flat": ["simulate.flat_frame=true"]}
    for name, extra in setups.items():
        cfg = load_config(CONFIGS / "paper_synthetic.yaml", [*base, *extra, f"output.dir={tmp_path / name}"])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            runs[name] = pipeline.run(cfg, tmp_path / name)
        fell_back = [w for w in caught if "localizing again with a free degree-2 wall gain" in str(w.message)]
        assert len(fell_back) == (name == "trusted")
    fallback = runs["trusted"]["photometry_fallback"]
    runs["gain"] = runs.pop("trusted")  # the fallback's result; the trusted run's is in its folder
    runs["trusted"] = json.loads((tmp_path / "trusted" / "result.json").read_text())
    assert runs["trusted"]["photometry_fallback"] == fallback and fallback["kept"] == "gain"
    assert fallback["gain"]["report"] == str(tmp_path / "trusted" / "gain") == runs["gain"]["report"]
    assert fallback["trusted"]["occluder_position"] == runs["trusted"]["occluder_position"]
    assert "photometry_fallback" not in runs["flat"]
    err = {k: r["metrics"]["occluder_error_m"] for k, r in runs.items()}
    assert err["trusted"] > 0.08 and err["flat"] < 0.005 and err["gain"] < 0.06, err
    assert runs["flat"]["stages"]["photo"]["values"]["meta"]["flat_field"]["gain_min"][0] < 0.85
    fitted = runs["gain"]["stages"]["refine"]["values"]["wall_gain"]
    v = vignetting(pipeline.build_geometry(cfg), 0.8)
    ratio = [lo / hi for lo, hi in zip(fitted["min"], fitted["max"], strict=True)]
    assert all(0.55 < r < 0.9 for r in ratio), (ratio, float(v.min()))  # measured 0.68-0.70 against 0.76
    assert fitted["applied"] == [True] * 3 and min(fitted["range_se"]) > 0
    assert runs["gain"]["pose_crb"]["model"]["gain"] == 2 and "gain_test" not in runs["gain"]["pose_crb"]
    # trusted, the wrong pose fits well (reduced chi-square ~1), but a wall gain explains more: warned
    trusted = runs["trusted"]["pose_crb"]
    assert trusted["gain_test"]["p_value"] < 1e-4 and "photometry_warning" in trusted
    assert fallback["range"] == max(trusted["gain_test"]["range"]) > 0.03
    assert "photometry_warning" not in runs["flat"]["pose_crb"]


def test_a_wall_gain_the_photo_does_not_resolve_is_not_divided_out(tmp_path):
    """SBR 1 with a degree-6 background and ``localize.gain: 2`` (8 % cos^4 vignetting): the
    background spans most of the gain's columns, so its fit follows the noise (gains of -1.6 to
    4.1 here, within the noise's range); divided out, it made the scene 14 times too bright
    (PSNR -20.6 dB). Such channels keep gain 1, and the run says so."""
    extra = ["simulate.sbr=1.0", "localize.background=6", "localize.method=profile", "localize.gain=2"]
    extra += ["simulate.vignetting=1.5", "localize.wall_resolution=[[32, 32], [32, 32], [32, 32]]"]
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra, f"output.dir={tmp_path / 'r'}"]
    )
    with pytest.warns(UserWarning, match=r"localize.gain: the photo does not resolve .*\(gain 1\)"):
        res = pipeline.run(cfg, tmp_path / "r")
    for stage in ("reconstruct", "refine"):
        gain = res["stages"][stage]["values"]["wall_gain"]
        assert gain["applied"] == [False] * 3, gain
        assert all(
            r < analysis.RESOLVED_RANGE * e for r, e in zip(gain["range"], gain["range_se"], strict=True)
        )
    assert res["metrics"]["psnr"] > 8.0, res["metrics"]  # measured 10.6 dB (-20.6 dB divided out)


def test_the_emitter_profile_that_explains_the_photo_best_is_the_runs(tmp_path):
    """``localize.emitter_fit``: the photo of an LCD-like scene (cos^1 x cos^12), configured as
    Lambertian, at the known pose: the listed profile cos^1 x cos^12 scores far above the
    configured one (7.5e3 log units), so the run models the scene with it (warned), and the check
    at the pose agrees. With a search, each profile is searched and the localize stage takes the
    chosen one's search."""
    extra = ["occluder.search=null", "simulate.emitter=[1, 12]", f"output.dir={tmp_path / 'r'}"]
    extra += ["localize.emitter_fit=[[1, 6], [1, 12], [1, 18]]"]
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra])
    with pytest.warns(UserWarning, match=r"model.emitter: the profile cos\^1 x cos\^12 .* at the known pose"):
        res = pipeline.run(cfg, tmp_path / "r")
    fit = res["emitter_fit"]
    assert fit["emitters"] == [[1.0, 6.0], [1.0, 12.0], [1.0, 18.0], [0.0, 0.0]]  # the configured one added
    assert fit["emitter"] == [1.0, 12.0] and fit["configured"] == [0.0, 0.0]
    assert max(fit["scores"]) - fit["scores"][3] > 5000 and "positions" not in fit
    assert fit["at_estimate"]["best"] == [1.0, 12.0] and fit["at_estimate"]["lead"] == 0.0
    assert (tmp_path / "r" / "figures" / "report-figure_emitter_fit.png").stat().st_size > 1000
    # searched: one search per profile, the chosen one's is the localize stage's
    extra = ["simulate.emitter=[1, 12]", "localize.emitter_fit=[[1, 12]]", "refine.enabled=false"]
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra, f"output.dir={tmp_path / 's'}"]
    )
    res = pipeline.run(cfg, tmp_path / "s")
    fit = res["emitter_fit"]
    assert len(fit["positions"]) == 2 and fit["emitter"] == fit["emitters"][int(np.argmax(fit["scores"]))]
    assert res["localization"]["position"] == fit["positions"][fit["emitters"].index(fit["emitter"])]
    # a simulated photo keeps the profile it was rendered with
    plain = load_config(CONFIGS / "paper_synthetic.yaml")
    again = pipeline.with_emitter(plain, [1, 12])
    assert again.model.emitter == (1.0, 12.0) and again.simulate.emitter == plain.model.emitter


@pytest.fixture(scope="module")
def known_pose_photo():
    """The default config's photo (the card at (0.52, 0.57, 0.30)) and its valid mask."""
    sim = pipeline.simulate_from_config(load_config(CONFIGS / "paper_synthetic.yaml"))[0]
    return sim.photo[0], torch.ones(1, *sim.photo.shape[-2:], dtype=torch.bool)


@pytest.mark.parametrize("off", [0.0, 0.005])
def test_a_known_pose_is_checked_against_the_photo(known_pose_photo, off):
    """No search, the pose given (the default config's photo and its refinement's first model):
    two iterations from it tell a pose 5 mm off (measured: a gain of 74.5 log units; warned) from
    the right one (7.5, within the model's own error; not warned)."""
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", ["occluder.search=null"])
    photo, valid = known_pose_photo
    ctx = {"cfg": cfg, "photo": {"photo": photo, "valid": valid}}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check = pipeline._pose_check(ctx, [0.52 + off, 0.57, 0.30])
    said = [str(w.message) for w in caught if "the photo prefers a pose" in str(w.message)]
    if off:
        assert check["score_gain"] > pipeline.POSE_CHECK_GAIN and len(said) == 1 and "warning" in check
        assert check["position"][0] < 0.52 + off - 0.002  # back toward the truth
    else:
        assert check["score_gain"] < pipeline.POSE_CHECK_GAIN and not said and "warning" not in check
        assert check["moved_m"] < 0.002


def test_a_pose_check_that_cannot_run_is_reported_not_raised(known_pose_photo, monkeypatch):
    import torchperiscope.localization as loc

    def refuse(*a, **k):
        raise PeriscopeError("pose: the occluder leaves the room")

    monkeypatch.setattr(loc, "refine", refuse)
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", ["occluder.search=null"])
    photo, valid = known_pose_photo
    with pytest.warns(UserWarning, match=r"pose_check: not computed \(pose: the occluder leaves the room\)"):
        out = pipeline._pose_check({"cfg": cfg, "photo": {"photo": photo, "valid": valid}}, [0.52, 0.57, 0.3])
    assert out == {"error": "pose: the occluder leaves the room"}


def test_a_constant_photo_finishes_without_a_pose_bound(tmp_path):
    """A constant photo (e.g. a photo divided by itself as its flat): the search warns that there
    is no shadow, there is no noise to bound the pose with, and the run still finishes."""
    np.save(tmp_path / "grey.npy", np.full((63, 63, 3), 0.3, np.float32))
    extra = ["simulate=null", "refine.enabled=false", f"output.dir={tmp_path / 'r'}"]
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra])
    with pytest.warns(UserWarning, match="pose_crb: not computed .the photo shows no noise"):
        res = pipeline.reconstruct(tmp_path / "grey.npy", cfg, tmp_path / "r")
    assert "error" in res["pose_crb"] and res["localization"]["reliable"] is False


def test_pose_crb_warns_when_a_free_background_takes_the_pose(tmp_path):
    """SBR 1 with a degree-6 background fitted: the photo no longer pins the position parallel to
    the wall down, and the run says so (it does not fail)."""
    extra = ["simulate.sbr=1.0", "localize.background=6", "localize.method=profile", "refine.enabled=false"]
    extra += ["localize.wall_resolution=[[32, 32], [32, 32], [32, 32]]"]  # one per width: the last counts
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra, f"output.dir={tmp_path / 'r'}"]
    )
    with pytest.warns(
        UserWarning, match=r"pose_crb: the photo bounds the occluder position only to .* degree-6"
    ):
        res = pipeline.run(cfg, tmp_path / "r")
    crb = res["pose_crb"]
    assert (
        crb["model"]["background"] == 6
        and crb["model"]["scene"] == [16, 16]
        and crb["model"]["wall"] == [32, 32]
    )
    assert max(crb["std_m"][0], crb["std_m"][2]) > 0.005 and "ambient frame" in crb["warning"]
    # the shapes scene is dark at its rectangle's edges: a lattice neighbour scores about as well
    assert "shifted by one patch" in crb["warning"] and "std_placed_m" not in crb
    assert min(crb["shift_neighbours"]["deficit"]) < pipeline.SHIFT_DEFICIT_WARNING


def test_the_pose_check_takes_the_neighbours_the_refinement_scored(monkeypatch):
    """With ``refine.hops`` the refinement scored the estimate's lattice neighbours on the pose
    check's model and photo already (``refinement.neighbours``): the check warns from those."""
    import torchperiscope.localization as loc

    monkeypatch.setattr(loc, "shift_neighbours", lambda *a, **k: pytest.fail("scored again"))
    near = {"offsets_m": [[0.0114 * i, 0.0, 0.0] for i in range(1, 9)], "deficit": [5.0, -1.5, *[100.0] * 6]}
    out, std, score = {}, torch.tensor([0.078, 0.0004, 0.046]), dict(background=6, gain=None)
    with pytest.warns(UserWarning, match=r"\+22.8 / \+0.0 mm away in x / z.* 1.5 log units higher"):
        pipeline._placement(out, std, None, None, None, None, score, None, near)
    assert out["shift_neighbours"] is near and "std_placed_m" not in out


def test_a_scene_lit_to_its_edges_fixes_its_placement(tmp_path):
    """SBR 1 with a degree-6 background, the rings scene, lit up to its rectangle's edges, on a
    126^2 photo and a 63^2 model wall (a 32^2 one holds too little of the edges' information), a
    3^3 grid over a 2 cm box about the truth (the check, not the search, is tested): the
    placement-free bound is as loose as for the shapes, but every lattice neighbour scores far
    lower, so the run reports the bound with the placement known (under the 5 mm) and does not
    warn about the pose."""
    extra = ["simulate.sbr=1.0", "localize.background=6", "localize.method=profile", "refine.enabled=false"]
    extra += [
        "simulate.scene=builtin:rings",
        "photo.resolution=[126, 126]",
        "localize.wall_resolution=[63, 63]",
    ]
    extra += [
        "occluder.search={x: [0.51, 0.53], y: [0.56, 0.58], z: [0.29, 0.31]}",
        "localize.grid=[3, 3, 3]",
    ]
    extra += ["localize.widths=[0.75]"]  # one stage: the grid's best point, the truth's
    cfg = load_config(
        CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, *extra, f"output.dir={tmp_path / 'r'}"]
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = pipeline.run(cfg, tmp_path / "r")
    crb = res["pose_crb"]
    assert not [w for w in caught if "bounds the occluder position" in str(w.message)]
    assert max(crb["std_m"][0], crb["std_m"][2]) > 0.005 and "warning" not in crb
    assert min(crb["shift_neighbours"]["deficit"]) > pipeline.SHIFT_DEFICIT_WARNING
    assert max(crb["std_placed_m"]) < 0.005 and res["metrics"]["occluder_error_m"] < 0.005


def test_a_photo_the_model_cannot_explain_is_flagged(tmp_path):
    """Light the model has no term for (a bright patch on the wall): the run finishes, and says
    that the fit leaves far more than the noise (reduced chi-square) so the estimate is suspect."""
    cfg = load_config(CONFIGS / "paper_synthetic.yaml", [*SMALL_SEARCH, f"output.dir={tmp_path / 'r'}"])
    pipeline.simulate(cfg, Path("builtin:shapes"), tmp_path / "photo.npy")
    photo = np.load(tmp_path / "photo.npy")
    photo[10:20, 30:40] += 0.2 * photo.mean()  # a lamp's sharp spot
    np.save(tmp_path / "photo.npy", photo)
    with pytest.warns(UserWarning, match=r"pose_crb: the model explains the photo only to .* the noise"):
        res = pipeline.reconstruct(tmp_path / "photo.npy", cfg, tmp_path / "rec")
    assert max(res["pose_crb"]["fit_chi2"]) > 4 and "suspect" in res["pose_crb"]["fit_warning"]
    # a 10 x 10 spot and a 63^2 photo's falloff peaking on its border are no impulses (the border
    # blocks, mirrored, read as 21 impulse values before they were left unjudged)
    assert res["photo"]["impulses"]["count"] == [0, 0, 0]


def test_a_noise_free_render_is_explained_to_the_models_own_error(tmp_path):
    """A photo without noise (a clean render): its residual is the model's own discretization
    error, not unmodelled light, so neither the fit nor the photometry check warns; the run reports
    that error (``model_floor``, relative to the photo's RMS) and the fit's noise level with it."""
    over = [*SMALL_SEARCH, "simulate.snr_db=null", f"output.dir={tmp_path / 'r'}"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = pipeline.run(load_config(CONFIGS / "paper_synthetic.yaml", over), tmp_path / "r")
    crb = res["pose_crb"]
    assert not [w for w in caught if "photometry" in str(w.message) or "explains the photo" in str(w.message)]
    assert all(1e-5 < f < 1e-2 for f in crb["model_floor"]) and max(crb["fit_chi2"]) < 4
    noise = crb["noise_sigma_model"]
    assert all(s > 10 * noise for s in crb["noise_sigma_fit"])  # the model's error dominates


def test_localize_and_refine_options_come_from_the_config():
    cfg = load_config(
        Path(pipeline.__file__).resolve().parents[1] / "configs" / "ambient.yaml",
        ["localize.method=projection", "localize.rank=7", "refine.iterations=[3, 2]"],
    )
    loc, ref = pipeline.localize_options(cfg), pipeline.refine_options(cfg)
    assert (loc["method"], loc["rank"], loc["background"]) == ("projection", 7, 6)
    assert loc["grid"] == cfg.localize.grid and loc["emitter"] == cfg.model.emitter
    assert (ref["method"], ref["background"], ref["iterations"]) == ("projection", 6, [3, 2])
    assert ref["widths"] == cfg.refine.widths
    own = replace(cfg, refine=replace(cfg.refine, method="evidence", background=4))
    mine = pipeline.refine_options(own)
    assert (mine["method"], mine["background"]) == ("evidence", 4)  # refine's own
    assert pipeline.localize_options(own)["method"] == "projection"  # the search keeps its own
    box = cfg.occluder.search
    assert pipeline.search_box(cfg) == {"x": box.x, "y": box.y, "z": box.z}


def test_the_run_keeps_the_last_positions_operator(tmp_path):
    cfg, cache = tiny(tmp_path / "r"), {}
    a = pipeline._operator(cfg, [0.52, 0.57, 0.30], cache=cache)
    assert pipeline._operator(cfg, [0.52, 0.57, 0.30], cache=cache) is a
    b = pipeline._operator(cfg, [0.53, 0.57, 0.30], cache=cache)
    assert b is not a and list(cache.values()) == [b]  # the last one only
    x = torch.rand(1, 3, *cfg.scene.resolution, generator=torch.Generator().manual_seed(0))
    fresh = pipeline._operator(cfg, [0.52, 0.57, 0.30])  # no cache: built anew, the same operator
    assert fresh is not a
    torch.testing.assert_close(fresh(x.to(fresh.dtype)), a(x.to(a.dtype)), rtol=0, atol=0)
    own = pipeline._operator(cfg, [0.53, 0.57, 0.30], pipeline.build_geometry(cfg, wall=(15, 15)), cache)
    assert own is not b and list(cache.values()) == [b]  # another geometry is not cached


def test_a_scene_recovered_as_zero_is_warned(tmp_path):
    """A constant photo at a known pose: no shadow to attribute to the scene, which comes back 0;
    the solver says so rather than returning a black image silently."""
    cfg = tiny(tmp_path)
    photo, valid = torch.ones(3, 21, 21), torch.ones(1, 21, 21, dtype=torch.bool)
    with pytest.warns(
        UserWarning, match=r"solver: the recovered scene is zero everywhere in channel\(s\) \[0, 1, 2\]"
    ):
        f, _ = pipeline._solve(cfg, photo, valid, cfg.occluder.position)
    assert float(f.abs().max()) == 0.0


def test_score_map_cells_are_centred_on_the_grid():
    """The score map's image puts each cell on its grid point (the extent half a cell beyond the
    first and last centres; before, the centres were the edges: a marker half a cell off), and a
    single-point axis gets a width instead of identical limits."""
    from torchperiscope.plotting import centre_extent

    assert centre_extent([0.1, 0.2, 0.3], [0.5]) == pytest.approx((0.05, 0.35, 0.499, 0.501))


@pytest.mark.slow
def test_a_mesh_file_is_localized_with_the_blurred_alike_search(tmp_path):
    """configs/mesh.yaml (the can of configs/meshes/can.obj, simulated with hard shadows on a finer
    model) on the small problem: its search (sharp shadows, photo and model blurred alike) ends
    within 5 mm after refinement (measured 4.4 mm localized, 3.9 mm refined). Table 1's soft widths,
    which blur the model only, lead the first stage 47 mm off; the sharper later stages bring it
    back only by re-centring (``localize.moves``: measured 2.2 / 3.3 mm with the default 2 moves;
    without moves 46.8 / 33.4 mm). About 50 s per run."""
    err = {}
    soft = ["localize.widths=[3.0, 1.5, 0.75]", "localize.blur=null"]
    for name, extra in (("blur", []), ("soft", soft), ("soft_no_moves", [*soft, "localize.moves=0"])):
        cfg = load_config(CONFIGS / "mesh.yaml", [*SMALL_SEARCH, *extra, f"output.dir={tmp_path / name}"])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = pipeline.run(cfg, tmp_path / name)
        err[name] = (res["metrics"]["localization_error_m"], res["metrics"]["occluder_error_m"])
    assert err["blur"][1] < 0.005 and err["soft"][1] < 0.005, err
    assert err["soft_no_moves"][0] > 0.03 and err["soft_no_moves"][1] > 0.02, err
