"""Resumable runner: interrupted runs resume without recomputing, atomic files, invalidation."""

import csv
import io
import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.runner import (
    Callback,
    PrintProgress,
    RunFolder,
    Runner,
    Stage,
    atomic_open,
    progress,
    progress_enabled,
)

CONFIG = {"a": {"k": 1}, "b": {"k": 2}, "c": {"k": 3}}


class Pipeline:
    """Three stages counting their calls; ``b`` raises while ``fail`` is set."""

    def __init__(self, gen: torch.Generator):
        self.calls = {"a": 0, "b": 0, "c": 0}
        self.fail = False
        self.gen = gen

    def a(self, ctx):
        self.calls["a"] += 1
        fig = _figure()
        return {"x": torch.rand(5, 3, generator=self.gen), "arr": np.arange(4.0), "score": 1.5, "fig": fig}

    def b(self, ctx):
        self.calls["b"] += 1
        if self.fail:
            raise RuntimeError("interrupted in b")
        return {"y": ctx["a"]["x"].sum(0), "n": int(ctx["a"]["arr"].sum()), "k": ctx["config"]["b"]["k"]}

    def c(self, ctx):
        self.calls["c"] += 1
        with atomic_open(ctx["run"].root / "c.txt", "w") as f:  # a file the stage writes itself
            f.write(str(ctx["config"]["c"]["k"]))
        return {"z": float(ctx["b"]["y"].sum()) + ctx["b"]["n"], "fig_path": str(ctx["a"]["fig"])}

    def stages(self):
        return [
            Stage("a", self.a, depends=("a",)),
            Stage("b", self.b, depends=("b",)),
            Stage("c", self.c, depends=("c",)),
        ]


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1], [1, 0])
    return fig


def _temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith(".") or p.suffix == ".tmp"]


def test_interrupted_run_resumes_without_recomputing(tmp_path, gen):
    p = Pipeline(gen)
    p.fail = True
    with pytest.raises(RuntimeError, match="interrupted in b"):
        Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 1, "c": 0}
    stages = sorted(f.name for f in (tmp_path / "stages").iterdir())
    assert stages == ["a.done.json", "a.npz", "a.pt"]  # nothing of b, no temporary file
    assert not (tmp_path / "result.json").exists() and _temp_files(tmp_path) == []
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "figures" / "a-fig.png").stat().st_size > 0

    p.fail = False
    result = Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 2, "c": 1}
    saved = torch.load(tmp_path / "stages" / "a.pt", weights_only=True)["x"]
    assert result["stages"]["b"]["values"] == {"n": 6, "k": 2}
    assert result["stages"]["c"]["values"]["z"] == pytest.approx(float(saved.sum()) + 6)
    assert result["stages"]["c"]["values"]["fig_path"] == str(tmp_path / "figures" / "a-fig.png")
    assert [result["stages"][s]["skipped"] for s in "abc"] == [True, False, False]
    assert json.loads((tmp_path / "result.json").read_text()) == json.loads(json.dumps(result))
    assert result["status"] == "ok" and all(result["stages"][s]["seconds"] >= 0 for s in "abc")

    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()  # everything reused
    assert p.calls == {"a": 1, "b": 2, "c": 1} and _temp_files(tmp_path) == []


def test_config_change_recomputes_from_the_first_affected_stage(tmp_path, gen):
    p = Pipeline(gen)
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    Runner(tmp_path, p.stages(), {**CONFIG, "c": {"k": 30}}, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 1, "c": 2}
    Runner(tmp_path, p.stages(), {**CONFIG, "b": {"k": 20}}, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 2, "c": 3}  # c follows b even though its own keys did not change
    # a recomputed upstream stage invalidates downstream markers even after a crash in between
    p.fail = True
    with pytest.raises(RuntimeError):
        Runner(tmp_path, p.stages(), {"a": {"k": 10}, "b": {"k": 20}, "c": {"k": 3}}, callbacks=[]).run()
    p.fail = False
    Runner(tmp_path, p.stages(), {"a": {"k": 10}, "b": {"k": 20}, "c": {"k": 3}}, callbacks=[]).run()
    assert p.calls == {"a": 2, "b": 4, "c": 4}
    whole = [Stage("a", p.a), Stage("b", p.b), Stage("c", p.c)]  # depends=None: the whole config
    Runner(tmp_path, whole, CONFIG, callbacks=[]).run()
    Runner(tmp_path, whole, {**CONFIG, "extra": 1}, callbacks=[]).run()
    assert p.calls == {"a": 4, "b": 6, "c": 6}


def test_other_code_recomputes_everything(tmp_path, gen):
    p = Pipeline(gen)
    assert Runner(tmp_path, p.stages(), CONFIG, callbacks=[], code="v1").run()["code"] == "v1"
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[], code="v1").run()
    assert p.calls == {"a": 1, "b": 1, "c": 1}
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[], code="v2").run()
    assert p.calls == {"a": 2, "b": 2, "c": 2}


def test_missing_stage_file_means_not_done(tmp_path, gen):
    p = Pipeline(gen)
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    (tmp_path / "stages" / "b.pt").unlink()
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 2, "c": 2}


def test_stale_result_is_removed_and_metrics_appended(tmp_path, gen):
    p = Pipeline(gen)
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["stage"], r["name"]) for r in rows] == [
        ("a", "score"),
        ("a", "seconds"),
        ("b", "n"),
        ("b", "k"),
        ("b", "seconds"),
        ("c", "z"),
        ("c", "seconds"),
    ]
    assert float(rows[0]["value"]) == 1.5 and len({r["run"] for r in rows}) == 1
    p.fail = True
    with pytest.raises(RuntimeError):
        Runner(tmp_path, p.stages(), {**CONFIG, "b": {"k": 5}}, callbacks=[]).run()
    assert not (tmp_path / "result.json").exists()
    assert not (tmp_path / "stages" / "b.done.json").exists() and not (tmp_path / "stages" / "b.pt").exists()


def test_atomic_open_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_open(target, "w") as f:
            f.write("partial")
            raise RuntimeError("disk full")
    assert target.read_text() == "old" and sorted(tmp_path.iterdir()) == [target]
    with atomic_open(target, "w") as f:
        f.write("new")
    assert target.read_text() == "new" and sorted(tmp_path.iterdir()) == [target]


def test_unsupported_output_leaves_no_stage_files(tmp_path):
    stages = [Stage("s", lambda ctx: {"t": torch.ones(2), "bad": object()})]
    with pytest.raises(TypeError, match="stage 's' output 'bad': unsupported type object"):
        Runner(tmp_path, stages, {}, callbacks=[]).run()
    assert list((tmp_path / "stages").iterdir()) == []
    with pytest.raises(TypeError, match="stage 's': expected a dict of outputs, got list"):
        Runner(tmp_path, [Stage("s", lambda ctx: [1])], {}, callbacks=[]).run()


def test_stage_validation():
    with pytest.raises(PeriscopeError, match="names must be unique"):
        Runner("unused", [Stage("a", dict), Stage("a", dict)], {})
    with pytest.raises(PeriscopeError, match="stage name 'config'"):
        Runner("unused", [Stage("config", dict)], {})
    with pytest.raises(PeriscopeError, match="stage name 'a/b'"):
        Runner("unused", [Stage("a/b", dict)], {})
    with pytest.raises(
        PeriscopeError, match="stage 'a': depends on 'solver.lamb', which is not in the config"
    ):
        Runner("unused", [Stage("a", dict, depends=("solver.lamb",))], {"solver": {"lam": 1}})


def test_callbacks_and_default_printer(tmp_path, capsys):
    events = []

    class Record(Callback):
        def on_stage_start(self, runner, stage, index):
            events.append(("start", stage.name, index))

        def on_stage_end(self, runner, stage, record):
            events.append(("end", stage.name, record["skipped"]))

        def on_stage_error(self, runner, stage, error):
            events.append(("error", stage.name, str(error)))

        def on_run_end(self, runner, result):
            events.append(("run_end", result["status"]))

    def boom(ctx):
        raise ValueError("boom")

    stages = [Stage("one", lambda ctx: {"v": 1}), Stage("two", boom)]
    with pytest.raises(ValueError):
        Runner(tmp_path, stages, {}, callbacks=[Record(), PrintProgress()]).run()
    stages[1] = Stage("two", lambda ctx: {"w": ctx["one"]["v"] + 1})
    Runner(tmp_path, stages, {}, callbacks=[Record(), PrintProgress()]).run()
    assert events == [
        ("start", "one", 0),
        ("end", "one", False),
        ("start", "two", 1),
        ("error", "two", "boom"),
        ("start", "one", 0),
        ("end", "one", True),
        ("start", "two", 1),
        ("end", "two", False),
        ("run_end", "ok"),
    ]
    lines = capsys.readouterr().err.splitlines()
    assert lines[:2] == ["[1/2] one: " + lines[0].split(": ")[1], "[2/2] two: failed (ValueError)"]
    assert lines[2] == "[1/2] one: reused" and lines[-1].startswith("run finished in ")
    Runner(tmp_path / "idle", [Stage("idle", lambda ctx: {})], {}, callbacks=[PrintProgress()]).run()
    assert capsys.readouterr().err.splitlines()[0] == "[1/1] idle: nothing to do"


def test_progress_switch(monkeypatch):
    monkeypatch.setenv("TORCHPERISCOPE_PROGRESS", "0")
    with progress(total=3) as bar:
        assert bar.disable and not progress_enabled()
    monkeypatch.setenv("TORCHPERISCOPE_PROGRESS", "1")
    assert progress_enabled()  # the pipeline's localize / refine print their progress lines then
    bar = progress(range(3), desc="loop", file=io.StringIO())
    assert not bar.disable and list(bar) == [0, 1, 2]
    monkeypatch.delenv("TORCHPERISCOPE_PROGRESS")
    assert progress(range(2)).disable  # stderr is not a TTY under pytest


def test_changed_input_file_recomputes_the_stages_reading_it(tmp_path, gen):
    photo = tmp_path / "photo.npy"
    np.save(photo, np.zeros(3))
    p = Pipeline(gen)
    config = {**CONFIG, "b": {"k": 2, "photo": str(photo)}}
    Runner(tmp_path / "run", p.stages(), config, callbacks=[]).run()
    Runner(tmp_path / "run", p.stages(), config, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 1, "c": 1}
    stat = photo.stat()
    np.save(photo, np.ones(3))  # same size; even with the old modification time, the content differs
    os.utime(photo, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    result = Runner(tmp_path / "run", p.stages(), config, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 2, "c": 2}  # b reads the file, c follows b
    assert [result["stages"][s]["skipped"] for s in "abc"] == [True, False, False]
    photo.touch()  # a new modification time alone: same content, reused
    Runner(tmp_path / "run", p.stages(), config, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 2, "c": 2}


def test_refuses_a_file_as_the_run_folder(tmp_path):
    (tmp_path / "important.txt").write_text("mine")
    with pytest.raises(PeriscopeError, match="important.txt: is a file, not a folder"):
        RunFolder(tmp_path / "important.txt").prepare()
    assert (tmp_path / "important.txt").read_text() == "mine"


def test_refuses_a_folder_that_is_not_a_run_folder(tmp_path, gen):
    user = tmp_path / "project"
    user.mkdir()
    (user / "config.yaml").write_text("mine")
    (user / "metrics.csv").write_text("my,data\n")
    p = Pipeline(gen)
    with pytest.raises(PeriscopeError, match="project: not empty and not a torchperiscope run folder"):
        Runner(user, p.stages(), CONFIG, callbacks=[]).run()
    assert sorted(f.name for f in user.iterdir()) == ["config.yaml", "metrics.csv"]
    assert (user / "config.yaml").read_text() == "mine" and p.calls == {"a": 0, "b": 0, "c": 0}
    empty = tmp_path / "empty"
    empty.mkdir()
    Runner(empty, p.stages(), CONFIG, callbacks=[]).run()
    assert (empty / "torchperiscope-run.txt").is_file()
    Runner(empty, p.stages(), CONFIG, callbacks=[]).run()  # a run folder: resumed
    assert p.calls == {"a": 1, "b": 1, "c": 1}
    (empty / "torchperiscope-run.txt").unlink()  # a run folder from before the file: still one
    Runner(empty, p.stages(), CONFIG, callbacks=[]).run()
    assert p.calls == {"a": 1, "b": 1, "c": 1} and (empty / "torchperiscope-run.txt").is_file()
    with pytest.raises(PeriscopeError, match="run folder: expected a path, got ''"):
        RunFolder("")


def test_changed_config_removes_stale_outputs_before_running(tmp_path, gen):
    p = Pipeline(gen)
    Runner(tmp_path, p.stages(), CONFIG, callbacks=[]).run()
    marker = json.loads((tmp_path / "stages" / "c.done.json").read_text())
    assert marker["written"] == ["c.txt"] and (tmp_path / "c.txt").read_text() == "3"
    p.fail = True
    with pytest.raises(RuntimeError, match="interrupted in b"):
        Runner(tmp_path, p.stages(), {**CONFIG, "a": {"k": 10}}, callbacks=[]).run()
    # nothing of the old a, b, c is left beside the new config: only what the new run wrote
    assert sorted(f.name for f in (tmp_path / "stages").iterdir()) == ["a.done.json", "a.npz", "a.pt"]
    assert not (tmp_path / "c.txt").exists() and "k: 10" in (tmp_path / "config.yaml").read_text()
    (tmp_path / "figures" / "a-fig.png").unlink()  # a marker pointing at a missing file is cleared too
    p.fail = False
    Runner(tmp_path, p.stages(), {**CONFIG, "a": {"k": 10}}, callbacks=[]).run()
    assert p.calls == {"a": 3, "b": 3, "c": 2} and (tmp_path / "figures" / "a-fig.png").is_file()


def test_warnings_are_stored_and_emitted_again_when_reused(tmp_path):
    def shadow(ctx):
        warnings.warn("no clear occluder shadow", UserWarning, stacklevel=2)
        return {"reliable": False}

    stages = [Stage("localize", shadow), Stage("report", lambda ctx: {"ok": True})]
    with pytest.warns(UserWarning, match="^no clear occluder shadow$"):
        first = Runner(tmp_path, stages, {}, callbacks=[]).run()
    assert first["stages"]["localize"]["warnings"] == ["no clear occluder shadow"]
    with pytest.warns(UserWarning, match=r"^no clear occluder shadow \(from reused stage localize\)$"):
        again = Runner(tmp_path, stages, {}, callbacks=[]).run()
    assert again["stages"]["localize"] == {**first["stages"]["localize"], "skipped": True}


def _strict(text: str):
    """json.loads that refuses NaN and Infinity, as JSON parsers outside Python do."""

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_files_are_strict_json_with_non_finite_numbers_as_null(tmp_path):
    def stage(ctx):
        return {"psnr": float("inf"), "ratio": np.float32("nan"), "nested": {"v": (1.0, -float("inf"))}}

    runner = Runner(tmp_path / "run", [Stage("a", stage)], {"k": 1}, callbacks=[])
    first = runner.run()
    expected = {"psnr": None, "ratio": None, "nested": {"v": [1.0, None]}}
    assert first["stages"]["a"]["values"] == expected
    assert _strict((tmp_path / "run" / "result.json").read_text())["stages"]["a"]["values"] == expected
    assert _strict(runner.folder.marker_path("a").read_text())["values"] == expected
    # the resumed run reloads what the fresh run handed on
    calls = []
    again = Runner(tmp_path / "run", [Stage("a", lambda ctx: calls.append(1) or {})], {"k": 1}, callbacks=[])
    assert again.run()["stages"]["a"]["values"] == expected and not calls
