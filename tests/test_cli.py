"""Command line: --print-config round trip, one-line errors and exit codes, a stub pipeline."""

import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

import torchperiscope
from torchperiscope._checks import PeriscopeError
from torchperiscope.cli import main
from torchperiscope.config import Config, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SYNTHETIC = str(CONFIGS / "paper_synthetic.yaml")
D11 = str(CONFIGS / "d11.yaml")


@pytest.fixture
def stub(monkeypatch):
    """A fake ``torchperiscope.pipeline`` recording its calls; ``stub.error`` is raised if set."""
    module = types.ModuleType("torchperiscope.pipeline")
    module.calls = []
    module.error = None

    def record(name):
        def fn(*args):
            module.calls.append((name, args))
            if module.error is not None:
                raise module.error
            return {"report": Path(args[-1]) / "report.html"} if name != "simulate" else {}

        return fn

    for name in ("run", "reconstruct", "simulate", "crb"):
        setattr(module, name, record(name))
    monkeypatch.setitem(sys.modules, "torchperiscope.pipeline", module)
    monkeypatch.setattr(torchperiscope, "pipeline", module, raising=False)
    return module


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("torchperiscope: error: ")
    return err[0]


def test_print_config_parses_back(capsys, stub):
    assert (
        main(
            [
                "run",
                SYNTHETIC,
                "--set",
                "solver.lam=0.02",
                "--set",
                "scene.resolution=[40, 40]",
                "--print-config",
            ]
        )
        == 0
    )
    printed = Config.from_dict(yaml.safe_load(capsys.readouterr().out))
    assert printed == load_config(SYNTHETIC, ["solver.lam=0.02", "scene.resolution=[40, 40]"])
    assert printed.solver.lam == 0.02 and printed.scene.resolution == (40, 40) and stub.calls == []


def test_unknown_key_exits_2_naming_it(capsys, stub):
    assert main(["run", SYNTHETIC, "--set", "solver.lamb=0.02"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == "torchperiscope: error: solver.lamb: unknown key; did you mean solver.lam?\n"


def test_unknown_key_in_file_and_missing_mesh_exit_2(tmp_path, capsys, stub):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("solver: {lam: 0.01, itertions: 3}\n")
    assert main(["run", str(cfg)]) == 2
    assert "solver.itertions: unknown key; did you mean solver.iterations?" in _one_error_line(capsys)
    cfg.write_text("occluder: {mesh: meshes/missing_part.obj}\nsimulate: {scene: 'builtin:x'}\n")
    assert main(["run", str(cfg)]) == 2
    line = _one_error_line(capsys)
    assert "occluder.mesh:" in line and str(tmp_path / "meshes" / "missing_part.obj") in line
    assert main(["run", str(tmp_path / "absent.yaml")]) == 2
    assert "absent.yaml: no such config file" in _one_error_line(capsys)
    assert stub.calls == []


def test_a_run_ends_with_what_it_found():
    """The line before ``report:``: the position, its bound, the truth's errors, the warnings."""
    from torchperiscope.cli import _outcome

    res = {
        "occluder_position": [0.52031, 0.57094, 0.3, 0.0, 0.0, 0.1],
        "pose_crb": {"std_m": [3e-4, 4.2e-4, 8e-5]},
        "metrics": {"occluder_error_m": 9.7e-4, "psnr": 20.3312},
        "stages": {"refine": {"warnings": ["a"]}, "evaluate": {"warnings": ["b", "c"]}},
    }
    assert _outcome(res) == (
        "occluder at (0.5203, 0.5709, 0.3000) m ± 0.3 / 0.4 / 0.1 mm (1 sd), 0.97 mm from the truth; "
        "scene 20.33 dB PSNR against the truth; 3 warnings above"
    )
    assert (
        _outcome({"occluder_position": [0.5, 0.6, 0.2], "pose_crb": None})
        == "occluder at (0.5000, 0.6000, 0.2000) m"
    )


def test_run_calls_the_pipeline(tmp_path, capsys, stub):
    out = tmp_path / "run1"
    assert main(["run", SYNTHETIC, "--out", str(out), "--set", "solver.iterations=7"]) == 0
    ((name, (cfg, out_dir)),) = stub.calls
    assert name == "run" and out_dir == out and cfg.output.dir == str(out) and cfg.solver.iterations == 7
    assert capsys.readouterr().out == f"torchperiscope: report: {out / 'report.html'}\n"
    assert main(["run", D11]) == 2  # no photo and no simulate section
    assert "photo.path: expected a photo to reconstruct or a simulate section" in _one_error_line(capsys)
    with pytest.raises(SystemExit):  # a blank --out would be the working folder
        main(["run", SYNTHETIC, "--out", " "])
    assert "argument --out: expected a path" in capsys.readouterr().err


def test_reconstruct_simulate_crb(tmp_path, capsys, stub):
    photo = tmp_path / "photo.npy"
    np.save(photo, np.zeros((5, 5, 3)))
    assert main(["reconstruct", str(photo), "--config", D11, "--out", str(tmp_path / "rec")]) == 0
    name, (photo_path, cfg, out_dir) = stub.calls[-1]
    assert (name, photo_path, cfg.photo.path, out_dir) == ("reconstruct", photo, str(photo), tmp_path / "rec")
    assert cfg.photo.truth is None
    assert (
        main(["reconstruct", str(photo), "--config", D11, "--out", str(tmp_path), "--truth", str(photo)]) == 0
    )
    assert stub.calls[-1][1][1].photo.truth == str(photo)
    assert (
        main(["reconstruct", str(photo), "--config", D11, "--out", str(tmp_path), "--truth", "gone.png"]) == 2
    )
    assert "photo.truth: ground-truth image" in _one_error_line(capsys)
    assert main(["reconstruct", str(tmp_path / "nope.npy"), "--config", D11, "--out", str(tmp_path)]) == 2
    assert "photo.path: photo" in _one_error_line(capsys)
    # the simulate section is dropped, not validated: its scene image need not exist
    gone = ["--set", "simulate.scene=gone.png"]
    assert main(["reconstruct", str(photo), "--config", SYNTHETIC, "--out", str(tmp_path), *gone]) == 0
    assert stub.calls[-1][1][1].simulate is None

    assert main(["simulate", D11, "--scene", "builtin:bars", "--out", str(tmp_path / "sim.npy")]) == 0
    name, (cfg, scene, out_path) = stub.calls[-1]
    assert (name, str(scene), out_path, cfg.simulate.scene) == (
        "simulate",
        "builtin:bars",
        tmp_path / "sim.npy",
        "builtin:bars",
    )
    assert cfg.simulate.snr_db == 45.0  # the section was created with defaults
    assert capsys.readouterr().out.splitlines()[-1] == f"torchperiscope: photo: {tmp_path / 'sim.npy'}"

    assert main(["crb", str(CONFIGS / "crb.yaml")]) == 0
    name, (cfg, out_dir) = stub.calls[-1]
    assert name == "crb" and cfg.analysis.crb and out_dir == Path("runs/crb")


def test_pipeline_errors_exit_codes_and_debug(tmp_path, capsys, stub):
    stub.error = PeriscopeError("photo: expected shape (3, H, W),\ngot (2, 5)")
    assert main(["run", SYNTHETIC, "--out", str(tmp_path)]) == 2
    assert _one_error_line(capsys) == "torchperiscope: error: photo: expected shape (3, H, W), got (2, 5)"
    stub.error = OSError(28, "No space left on device")
    assert main(["run", SYNTHETIC, "--out", str(tmp_path)]) == 1
    assert _one_error_line(capsys) == "torchperiscope: error: [Errno 28] No space left on device"
    assert main(["run", SYNTHETIC, "--out", str(tmp_path), "--debug"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and err.endswith("No space left on device\n")
    stub.error = KeyboardInterrupt()
    assert main(["run", SYNTHETIC, "--out", str(tmp_path)]) == 130


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "photo.npy"])  # --config and --out are required
    assert (
        e.value.code == 2
        and "the following arguments are required: --config, --out" in capsys.readouterr().err
    )


def test_warnings_print_as_one_line(tmp_path, capsys, stub):
    """A warning from the pipeline is one ``torchperiscope: warning:`` line (not the Python file and
    source line that raised it); with ``--debug`` a Python warning as raised."""

    def run(*args):
        warnings.warn("photo: only 2.5 % of the pixels\n are valid", UserWarning, stacklevel=1)
        return {"report": tmp_path / "report.html"}

    stub.run = run
    assert main(["run", SYNTHETIC, "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err == ["torchperiscope: warning: photo: only 2.5 % of the pixels are valid"]
    with pytest.warns(UserWarning, match="photo: only 2.5 %"):
        assert main(["run", SYNTHETIC, "--out", str(tmp_path), "--debug"]) == 0
