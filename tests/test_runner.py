"""Resumable runner: interrupted runs resume without recomputing, atomic files, invalidation."""

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.runner import Callback, PrintProgress, Runner, Stage, atomic_open, progress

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


def test_progress_switch(monkeypatch):
    monkeypatch.setenv("TORCHPERISCOPE_PROGRESS", "0")
    with progress(total=3) as bar:
        assert bar.disable
    monkeypatch.setenv("TORCHPERISCOPE_PROGRESS", "1")
    bar = progress(range(3), desc="loop", file=io.StringIO())
    assert not bar.disable and list(bar) == [0, 1, 2]
    monkeypatch.delenv("TORCHPERISCOPE_PROGRESS")
    assert progress(range(2)).disable  # stderr is not a TTY under pytest
