"""Typed configs: shipped files, YAML round trip, unknown keys, overrides, validation, paths."""

from dataclasses import replace
from pathlib import Path

import pytest
import torch
import yaml

from torchperiscope._checks import PeriscopeError
from torchperiscope.config import Config, apply_overrides, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
NAMES = ["paper_synthetic", "d11", "chair", "ambient", "ambient_frame", "crb", "mesh"]


@pytest.mark.parametrize("name", NAMES)
def test_shipped_configs_load_and_round_trip(name, tmp_path):
    cfg = load_config(CONFIGS / f"{name}.yaml")
    saved = tmp_path / "resolved.yaml"
    saved.write_text(cfg.dump_yaml())
    assert load_config(saved) == cfg
    assert cfg.wall.depth == 1.03 and cfg.scene.x == (0.021, 0.429) and cfg.scene.z == (0.136, 0.4445)
    assert cfg.photo.resolution == (126, 126) and cfg.output.dir == f"runs/{name}"


def test_shipped_config_values():
    d11, chair = load_config(CONFIGS / "d11.yaml"), load_config(CONFIGS / "chair.yaml")
    assert (d11.wall.x, d11.wall.z) == ((0.521, 0.9582), (0.048, 0.4852))
    assert (d11.occluder.mesh, d11.occluder.size, d11.occluder.position) == (
        "card_with_bar",
        0.075,
        (0.475, 0.57, 0.214),
    )
    assert d11.model.emitter == (1.0, 18.0) and d11.scene.resolution == (29, 36) and d11.simulate is None
    assert (chair.wall.x, chair.wall.z) == ((0.543, 0.944), (0.064, 0.465))
    assert (chair.occluder.mesh, chair.occluder.position) == ("chair", (0.52, 0.60, 0.23))
    syn = load_config(CONFIGS / "paper_synthetic.yaml")
    assert (syn.occluder.mesh, syn.occluder.size, syn.occluder.position) == ("card", 0.05, (0.52, 0.57, 0.30))
    # the default run localizes in a 12 cm box whose grid points miss the truth
    box = syn.occluder.search
    assert syn.scene.resolution == (50, 50)
    assert (box.x, box.y, box.z) == ((0.45, 0.57), (0.50, 0.62), (0.25, 0.37))
    known = load_config(CONFIGS / "paper_synthetic.yaml", ["occluder.search=null"])
    assert known.occluder.search is None
    sim = syn.simulate
    assert (sim.scene, sim.resolution, sim.photo_resolution, sim.snr_db, sim.sbr) == (
        "builtin:shapes",
        (100, 100),
        (1008, 1008),
        45.0,
        None,
    )
    ambient = load_config(CONFIGS / "ambient.yaml")
    assert ambient.simulate.sbr == 1.0
    assert ambient.localize.background == 6 and syn.localize.background == 0  # the ambient-light model
    assert (ambient.localize.method, syn.localize.method) == ("profile", "evidence")
    assert ambient.refine.background is None and syn.refine.background is None  # None: as localize
    assert ambient.refine.spread == (0.003, 0.009) and syn.refine.spread == ()  # 13 starts / one
    assert ambient.solver.background == 2 and syn.solver.background == 0
    no_ambient = replace(
        ambient,
        simulate=replace(ambient.simulate, sbr=None),
        output=syn.output,
        localize=syn.localize,
        refine=syn.refine,
        solver=syn.solver,
    )
    assert no_ambient == syn
    crb = load_config(CONFIGS / "crb.yaml")
    assert crb.analysis.crb is True and replace(crb, analysis=d11.analysis, output=d11.output) == d11
    # a mesh file (resolved against the config's folder), a blurred-alike search, a 252^2 simulation
    mesh = load_config(CONFIGS / "mesh.yaml")
    assert mesh.occluder.mesh == str(CONFIGS / "meshes" / "can.obj")
    assert (mesh.localize.widths, mesh.localize.blur) == ((0.25, 0.25, 0.25), (4.0, 2.0, 1.0))
    assert replace(
        mesh,
        occluder=replace(mesh.occluder, mesh="card"),
        localize=syn.localize,
        simulate=replace(mesh.simulate, photo_resolution=(1008, 1008), quadrature=8),
        output=syn.output,
    ) == syn


def test_defaults_and_plain_dict():
    cfg = Config.from_dict({})
    d = cfg.to_dict()
    assert d["solver"] == {
        "lam": 0.001,
        "iterations": 200,
        "tol": 1e-5,
        "monotone": False,
        "differencing": True,
        "upper_bound": None,
        "background": 0,
    }
    assert d["scene"]["resolution"] == [29, 36] and d["simulate"] is None and d["occluder"]["search"] is None
    assert Config.from_dict(yaml.safe_load(cfg.dump_yaml())) == cfg
    assert cfg.model.torch_dtype is torch.float32 and cfg.model.torch_device() == torch.device("cpu")


@pytest.mark.parametrize(
    "data,message",
    [
        ({"solver": {"lamb": 0.1}}, "solver.lamb: unknown key; did you mean solver.lam?"),
        ({"solvr": {}}, "solvr: unknown key; did you mean solver?"),
        (
            {"occluder": {"search": {"x": [0, 1], "y": [0.1, 0.2], "z": [0, 1], "w": 1}}},
            "occluder.search.w: unknown",
        ),
        ({"scene": {"x": [0.4, 0.1]}}, "scene.x: expected finite [lo, hi] with lo < hi, got [0.4, 0.1]"),
        ({"scene": {"resolution": [0, 3]}}, "scene.resolution[0]: expected an integer >= 1, got 0"),
        ({"scene": {"resolution": [2.5, 3]}}, "scene.resolution[0]: expected an integer >= 1, got 2.5"),
        ({"scene": {"resolution": [3]}}, "scene.resolution: expected [rows, columns]"),
        ({"photo": {"resolution": [1, 32]}}, "photo.resolution[0]: expected an integer >= 3, got 1"),
        ({"photo": {"resolution": [6, 6]}}, "photo.resolution: expected (rows - 2) x (columns - 2) >= 25"),
        ({"localize": {"wall_resolution": [2, 16]}}, "localize.wall_resolution[0]: expected an integer >= 3"),
        ({"localize": {"wall_resolution": [[8, 8], [8, 8], [8, 2]]}}, "localize.wall_resolution[2][1]:"),
        ({"refine": {"wall_resolutions": [[42, 42], [1, 1]]}}, "refine.wall_resolutions[1][0]: expected"),
        ({"wall": {"depth": -1}}, "wall.depth: expected a finite number > 0, got -1"),
        ({"solver": {"iterations": True}}, "solver.iterations: expected an integer >= 1, got True"),
        ({"solver": {"lam": "abc"}}, "solver.lam: expected a number, got 'abc'"),
        ({"solver": {"monotone": "yes"}}, "solver.monotone: expected true or false"),
        ({"model": {"visibility": "fuzzy"}}, "model.visibility: expected one of hard, soft, got 'fuzzy'"),
        ({"photo": {"saturation": 1.5}}, "photo.saturation: expected a number in (0, 1]"),
        ({"photo": {"corners": [[1, 2]]}}, "photo.corners: expected 4 pixel positions"),
        ({"photo": {"white_balance": [1, 0, 1]}}, "photo.white_balance[1]: expected a finite number > 0"),
        ({"refine": {"widths": []}}, "refine.widths: expected a non-empty list"),
        ({"refine": {"spread": [0.003, -0.01]}}, "refine.spread[1]: expected a finite number > 0"),
        ({"refine": {"spread": 0.003}}, "refine.spread: expected a list of distances"),
        ({"refine": {"max_step": 0}}, "refine.max_step: expected a finite number > 0"),
        ({"localize": {"gain": 0}}, "localize.gain: expected an integer >= 1, got 0"),
        ({"localize": {"blur": [4, 2]}}, "localize.blur: expected one sd per width (3), got 2"),
        ({"localize": {"gain": 2, "gain_fallback": 2}}, "localize.gain_fallback: needs localize.gain null"),
        (
            {"localize": {"gain_fallback": 2, "method": "projection"}},
            "localize.method: projection has no scene fit to carry localize.gain",
        ),
        ({"localize": {"blur": [4, -1, 1]}}, "localize.blur[1]: expected a finite number >= 0"),
        (
            {"localize": {"gain": 2, "method": "projection"}},
            "localize.method: projection has no scene fit to carry localize.gain",
        ),
        (
            {"localize": {"gain": 2}, "refine": {"method": "projection"}},
            "refine.method: projection has no scene fit",
        ),
        (
            {"localize": {"emitter_fit": [[1, 18]]}, "refine": {"method": "projection"}},
            "localize.emitter_fit: the profiles are compared by their log-likelihood",
        ),
        (
            {
                "localize": {"emitter_fit": [[1, 18]], "method": "projection"},
                "refine": {"method": "evidence"},
            },
            "localize.emitter_fit: the profiles are compared by their log-likelihood",
        ),
        (
            {"localize": {"emitter_fit": [[1, -2]]}},
            "localize.emitter_fit[0][1]: expected a finite number >= 0",
        ),
        ({"localize": {"emitter_fit": [1, 18]}}, "localize.emitter_fit[0]: expected [horizontal, vertical]"),
        ({"localize": {"emitter_fit": []}}, "localize.emitter_fit: expected a list of emitters"),
        (
            {"simulate": {"scene": "builtin:x", "vignetting": -1}},
            "simulate.vignetting: expected a finite number > 0",
        ),
        (
            {"localize": {"widths": [4, 1], "wall_resolution": [[32, 32], [63, 63], [126, 126]]}},
            "localize.wall_resolution: expected one [rows, columns] or one per width (2), got 3",
        ),
        (
            {"localize": {"scene_resolution": [[16, 16], [0, 16]]}},
            "localize.scene_resolution[1][0]: expected",
        ),
        ({"occluder": {"position": [0.4, 1.2, 0.2]}}, "occluder.position: y = 1.2 must lie strictly between"),
        ({"occluder": {"position": [0.4, 0.0, 0.2]}}, "occluder.position: y = 0.0 must lie strictly between"),
        ({"occluder": {"search": {"x": [0, 1], "y": [0.1, 1.5], "z": [0, 1]}}}, "occluder.search.y: y = 1.5"),
        ({"occluder": {"search": {"x": [0, 1]}}}, "occluder.search.y: missing (required)"),
        ({"simulate": {}}, "simulate.scene: missing (required)"),
        ({"simulate": {"scene": "builtin:"}}, "simulate.scene: expected 'builtin:NAME' with a name"),
        ({"simulate": {"scene": "builtin:x", "photo_resolution": [100, 200]}}, "simulate.photo_resolution"),
        ({"simulate": {"scene": "builtin:x", "position": [0.5, 2.0, 0.2]}}, "simulate.position: y = 2.0"),
        ({"solver": 3}, "solver: expected a mapping, got 3"),
        (
            {"simulate": {"scene": "builtin:x", "ambient_frame": 1}},
            "simulate.ambient_frame: expected true or false",
        ),
        (
            {"simulate": {"scene": "builtin:x", "ambient_frame": True}},
            "simulate.ambient_frame: needs ambient light",
        ),
    ],
)
def test_invalid_values_name_the_field(data, message):
    with pytest.raises(PeriscopeError) as err:
        Config.from_dict(data)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_numeric_strings_and_null_sections():
    cfg = Config.from_dict({"solver": {"tol": "1e-6"}, "occluder": {"search": None}, "simulate": None})
    assert cfg.solver.tol == 1e-6 and cfg.occluder.search is None and cfg.simulate is None


def test_overrides(tmp_path):
    base = {"solver": {"lam": 0.01}}
    out = apply_overrides(
        base,
        ["solver.lam=0.02", "scene.resolution=[10, 12]", "simulate.scene=builtin:x", "solver.upper_bound="],
    )
    assert out == {
        "solver": {"lam": 0.02, "upper_bound": None},
        "scene": {"resolution": [10, 12]},
        "simulate": {"scene": "builtin:x"},
    }
    assert base == {"solver": {"lam": 0.01}}  # not modified
    cfg = Config.from_dict(out)
    assert cfg.solver.lam == 0.02 and cfg.scene.resolution == (10, 12) and cfg.simulate.seed == 0
    assert (
        Config.from_dict(apply_overrides({"simulate": {"scene": "builtin:x"}}, ["simulate=null"])).simulate
        is None
    )
    # a mapping for a section is merged into it, as in a YAML file
    occluder = {"mesh": "card", "size": 0.05, "search": {"x": [0, 1], "y": [0.1, 0.2], "z": [0, 1]}}
    out = apply_overrides({"occluder": occluder}, ["occluder={size: 0.06, search: {y: [0.2, 0.3]}}"])
    assert out["occluder"] == {**occluder, "size": 0.06, "search": {**occluder["search"], "y": [0.2, 0.3]}}
    assert apply_overrides({}, ["simulate={scene: 'builtin:x'}"]) == {"simulate": {"scene": "builtin:x"}}
    assert apply_overrides({"occluder": occluder}, ["occluder.search=null"])["occluder"]["search"] is None


@pytest.mark.parametrize(
    "item,message",
    [
        ("solver.lamb=1", "solver.lamb: unknown key; did you mean solver.lam?"),
        ("sover.lam=1", "sover: unknown key; did you mean solver?"),
        ("solver.lam.x=1", "solver.lam.x: solver.lam is a value, not a section"),
        ("solver.lam", "--set: expected KEY=VALUE, got 'solver.lam'"),
        ("=3", "--set: expected KEY=VALUE"),
        ("solver.lam=[1", "--set solver.lam: cannot read value '[1' as YAML"),
        ("occluder=null", "occluder: a section, cannot be null (set its keys instead)"),
        ("occluder.search={x: [0, 1], w: 1}", "occluder.search.w: unknown key"),
        ("solver={lam: 1, lam: 2}", "--set solver: line 1: duplicate key 'lam' (first on line 1)"),
    ],
)
def test_bad_overrides(item, message):
    with pytest.raises(PeriscopeError) as err:
        apply_overrides({}, [item])
    assert message in str(err.value)


def test_paths_relative_to_the_config_file(tmp_path, monkeypatch):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "photo.npy").write_bytes(b"")
    (tmp_path / "data" / "dark.npy").write_bytes(b"")
    (tmp_path / "data" / "truth.png").write_bytes(b"")
    # a 5 cm card around the file's origin (the config checks where its vertices are posed)
    (tmp_path / "data" / "part.obj").write_text("v 0 0 0\nv 0.05 0 0\nv 0.05 0 0.05\nv 0 0 0.05\nf 1 2 3 4\n")
    (tmp_path / "scene.png").write_bytes(b"")
    cfg_file = tmp_path / "data" / "cfg.yaml"
    cfg_file.write_text(
        "photo: {path: photo.npy, ambient: dark.npy, truth: truth.png}\noccluder: {mesh: part.obj}\n"
        "simulate: null\noutput: {dir: ~/runs/x}\n"
    )
    sim_file = tmp_path / "data" / "sim.yaml"
    sim_file.write_text("occluder: {mesh: part.obj}\nsimulate: {scene: ../scene.png}\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    cfg = load_config(cfg_file)
    assert Path(cfg.photo.path) == tmp_path / "data" / "photo.npy"
    assert Path(cfg.photo.truth) == tmp_path / "data" / "truth.png"
    assert cfg.output.dir == str(tmp_path / "home" / "runs" / "x")  # ~ expanded, as input paths are
    assert Path(cfg.photo.ambient) == tmp_path / "data" / "dark.npy"
    assert Path(cfg.occluder.mesh) == tmp_path / "data" / "part.obj"
    assert Path(load_config(sim_file).simulate.scene).resolve() == tmp_path / "scene.png"
    (elsewhere / "other.npy").write_bytes(b"")  # overrides are relative to the working directory
    assert Path(load_config(cfg_file, ["photo.path=other.npy"]).photo.path) == elsewhere / "other.npy"
    assert load_config(cfg_file, ["occluder.mesh=chair"]).occluder.mesh == "chair"


def test_missing_input_files_are_named(tmp_path):
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text("occluder: {mesh: parts/missing.obj}\n")
    with pytest.raises(PeriscopeError, match=r"occluder.mesh: .* file .*parts/missing.obj not found"):
        load_config(cfg_file)
    with pytest.raises(PeriscopeError, match=r"photo.path: photo .*nope.npy not found"):
        Config.from_dict({"photo": {"path": str(tmp_path / "nope.npy")}})
    with pytest.raises(PeriscopeError, match=r"photo.ambient: ambient frame .*dark.npy not found"):
        Config.from_dict({"photo": {"ambient": str(tmp_path / "dark.npy")}})
    with pytest.raises(PeriscopeError, match=r"photo.path: photo .* is a directory, not a file"):
        Config.from_dict({"photo": {"path": str(tmp_path)}})


def test_ambient_frame_configs():
    frame = load_config(CONFIGS / "ambient_frame.yaml")
    assert frame.simulate.ambient_frame and frame.simulate.sbr == 1.0 and frame.photo.ambient is None
    assert not load_config(CONFIGS / "ambient.yaml").simulate.ambient_frame


def test_bad_files(tmp_path):
    with pytest.raises(PeriscopeError, match="no such config file"):
        load_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("solver: {lam: [1, 2\n")
    with pytest.raises(PeriscopeError, match=r"bad.yaml: not valid YAML") as err:
        load_config(bad)
    assert "\n" not in str(err.value)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(PeriscopeError, match="expected a mapping of sections at the top level, got list"):
        load_config(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(empty) == Config.from_dict({})
    bad.write_bytes("solver: {lam: 0.1}\n".encode("utf-16"))
    with pytest.raises(PeriscopeError, match=r"bad.yaml: not UTF-8 text \(invalid start byte at byte 0\)"):
        load_config(bad)


def test_duplicate_keys_are_refused(tmp_path):
    cfg_file = tmp_path / "dup.yaml"
    cfg_file.write_text("solver:\n  lam: 0.1\nsolver:\n  iterations: 5\n")
    with pytest.raises(PeriscopeError, match=r"dup.yaml: line 3: duplicate key 'solver' \(first on line 1\)"):
        load_config(cfg_file)
    cfg_file.write_text("solver:\n  lam: 0.1\n  tol: 0\n  lam: 0.2\n")
    with pytest.raises(PeriscopeError, match=r"dup.yaml: line 4: duplicate key 'lam' \(first on line 2\)"):
        load_config(cfg_file)
    # a YAML merge key is not a duplicate: keys after it override the merged ones
    cfg_file.write_text("solver:\n  <<: {lam: 0.1, iterations: 5}\n  lam: 0.2\n")
    assert load_config(cfg_file).solver.lam == 0.2 and load_config(cfg_file).solver.iterations == 5


def test_localize_resolutions_per_width():
    cfg = Config.from_dict({"localize": {"widths": [4, 1.5], "wall_resolution": [[32, 32], [63, 63]]}})
    assert cfg.localize.wall_resolution == ((32, 32), (63, 63)) and cfg.localize.scene_resolution == (16, 16)


def test_a_mesh_file_is_placed_by_its_vertices(tmp_path):
    """A mesh file is in world metres: position [0, 0, 0] puts it where the file does (before:
    refused, the reference point being on the scene plane), and a position that moves its vertices
    behind the wall is refused (before: accepted, the reference point being in front of it)."""
    obj = tmp_path / "card.obj"
    obj.write_text("v 0.5 0.57 0.2\nv 0.55 0.57 0.2\nv 0.55 0.57 0.25\nv 0.5 0.57 0.25\nf 1 2 3 4\n")
    cfg = Config.from_dict({"occluder": {"mesh": str(obj), "position": [0, 0, 0]}, "simulate": None})
    assert cfg.occluder.position == (0.0, 0.0, 0.0)
    with pytest.raises(
        PeriscopeError, match=r"occluder.position: y = 0.5 puts its vertices at y in \[1.07, 1.07\]"
    ):
        Config.from_dict({"occluder": {"mesh": str(obj), "position": [0, 0.5, 0]}, "simulate": None})
    mm = tmp_path / "card_mm.obj"  # the same card in millimetres: 50 m across
    mm.write_text("v 0 0 0\nv 50 0 0\nv 50 0 50\nv 0 0 50\nf 1 2 3 4\n")
    with pytest.warns(
        UserWarning, match="occluder.mesh: the occluder spans 50 m, .* is the mesh in millimetres"
    ):
        Config.from_dict({"occluder": {"mesh": str(mm), "position": [0.3, 0.5, 0.2]}, "simulate": None})
    box = {"x": [-0.01, 0.01], "y": [-0.6, 0.01], "z": [-0.01, 0.01]}
    with pytest.raises(
        PeriscopeError, match=r"occluder.search.y: y = -0.6 puts its vertices at y in \[-0.03"
    ):
        Config.from_dict(
            {"occluder": {"mesh": str(obj), "position": [0, 0, 0], "search": box}, "simulate": None}
        )
