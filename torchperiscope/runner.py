"""A generic, resumable stage runner (no physics): stages, callbacks, run folder, progress bars.

A :class:`Runner` calls an ordered list of :class:`Stage` s. Each stage is ``fn(context) ->
dict`` of outputs; ``context`` holds ``"config"`` (the plain config dict), ``"run"`` (the
:class:`RunFolder`) and one entry per finished stage, ``context[name] -> outputs``. Outputs may be
tensors, numpy arrays, JSON values (numbers, strings, bools, None, lists/dicts of them) and
matplotlib figures; JSON files are strict JSON, a non-finite number written (and reloaded) as null.
Run folder layout::

    torchperiscope-run.txt      identifies a run folder (written when the runner creates it)
    config.yaml                 resolved config, rewritten at every start
    stages/<name>.pt            the stage's tensors (torch.save; reloaded on the CPU)
    stages/<name>.npz           the stage's numpy arrays
    stages/<name>.done.json     marker: fingerprint, upstream marker ids, seconds, JSON values, files,
                                warnings
    figures/<name>-<key>.png    figures (the context holds their Path; the figure is closed)
    metrics.csv                 appended: run, stage, name, value for every numeric output and timing
    result.json                 only after a successful run (removed when a run starts)

An existing folder that is not empty must be a run folder (``torchperiscope-run.txt``, or stage
markers from before it existed): the runner refuses to write into anything else. Every file is
written atomically (temporary file in the same folder, then ``os.replace``) and the marker last, so
a stage without a marker is not finished. Files a stage writes itself at the top of the run folder
(e.g. ``scene.npy``) are listed in its marker and removed with it.

Resuming: a stage is skipped, and its outputs reloaded, when its marker exists, its fingerprint
matches, and every upstream stage was itself reused. The fingerprint covers the stage name, the
runner's ``code`` identifier, the config values named by ``Stage.depends`` (the whole config when
None) and every input file among them: each string value that is the absolute path of an existing
file adds the file's SHA-256 (files up to 64 MiB) or its size and modification time (larger ones).
From the first stage whose inputs changed on, everything is recomputed: at the start of a run the
markers and files of those stages are removed, so a failed run leaves no stale outputs. Warnings a
stage raised are stored in its marker and emitted again (marked as such) when it is reused.

Example:
    >>> import tempfile
    >>> stages = [Stage("a", lambda ctx: {"x": 2.0}), Stage("b", lambda ctx: {"y": ctx["a"]["x"] + 1})]
    >>> Runner(tempfile.mkdtemp(), stages, {"k": 1}, callbacks=[]).run()["stages"]["b"]["values"]
    {'y': 3.0}
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import math
import os
import re
import sys
import tempfile
import time
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import torch
import yaml

from torchperiscope._checks import PeriscopeError

if TYPE_CHECKING:
    from tqdm import tqdm

__all__ = [
    "Stage",
    "Callback",
    "PrintProgress",
    "RunFolder",
    "Runner",
    "atomic_open",
    "json_ready",
    "progress",
    "progress_enabled",
]

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
_RESERVED = ("config", "run")
_HASH_LIMIT = 64 << 20  # input files up to this size are fingerprinted by content


@dataclass(frozen=True)
class Stage:
    """A named step: ``fn(context) -> dict`` of outputs; ``depends``: dotted config keys it reads."""

    name: str
    fn: Callable[[dict[str, Any]], Mapping[str, Any]]
    depends: tuple[str, ...] | None = None


class Callback:
    """Hooks called by :class:`Runner`; override any of them."""

    def on_stage_start(self, runner: Runner, stage: Stage, index: int) -> None:
        """Before stage ``index`` (0-based) is computed or reloaded."""

    def on_stage_end(self, runner: Runner, stage: Stage, record: dict[str, Any]) -> None:
        """After a stage; ``record`` has ``seconds``, ``skipped``, ``values``, ``files``, ``warnings``."""

    def on_stage_error(self, runner: Runner, stage: Stage, error: BaseException) -> None:
        """When a stage raised; the exception propagates afterwards."""

    def on_run_end(self, runner: Runner, result: dict[str, Any]) -> None:
        """After ``result.json`` was written."""


class PrintProgress(Callback):
    """One line per stage on ``stream`` (default stderr): ``[2/5] localize: 3.21 s`` (``reused``;
    ``nothing to do`` for a stage that produced nothing)."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream

    def _print(self, text: str) -> None:
        print(text, file=self.stream or sys.stderr, flush=True)

    def on_stage_start(self, runner: Runner, stage: Stage, index: int) -> None:
        self._index = f"[{index + 1}/{len(runner.stages)}]"

    def on_stage_end(self, runner: Runner, stage: Stage, record: dict[str, Any]) -> None:
        state = "reused" if record["skipped"] else f"{record['seconds']:.2f} s"
        if not (record["values"] or record["files"]):  # a stage the config does not use
            state = "nothing to do"
        self._print(f"{self._index} {stage.name}: {state}")

    def on_stage_error(self, runner: Runner, stage: Stage, error: BaseException) -> None:
        self._print(f"{self._index} {stage.name}: failed ({type(error).__name__})")

    def on_run_end(self, runner: Runner, result: dict[str, Any]) -> None:
        self._print(f"run finished in {result['seconds']:.2f} s: {runner.folder.result_path}")


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; on success ``os.replace`` it onto ``path``.

    On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as f:
            yield f
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def progress(
    iterable: Iterable[Any] | None = None, *, total: int | None = None, desc: str | None = None, **kwargs: Any
) -> tqdm:
    """A tqdm bar on stderr, disabled unless stderr is a TTY; ``TORCHPERISCOPE_PROGRESS=0`` turns it
    off, ``=1`` on. Use as ``for x in progress(xs, desc="FISTA")`` or ``with progress(total=n) as bar``.
    """
    from tqdm import tqdm  # noqa: F811 (lazy import of the annotated class)

    kwargs.setdefault("leave", False)
    return tqdm(
        iterable, total=total, desc=desc, disable=not progress_enabled(), dynamic_ncols=True, **kwargs
    )


def progress_enabled() -> bool:
    """Whether progress is shown: stderr is a TTY, or ``TORCHPERISCOPE_PROGRESS`` says 1 (0: never)."""
    env = os.environ.get("TORCHPERISCOPE_PROGRESS")
    return env == "1" if env in ("0", "1") else sys.stderr.isatty()


class RunFolder:
    """Paths and atomic file operations of one run folder (see the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        if isinstance(root, str) and not root:
            raise PeriscopeError("run folder: expected a path, got ''")
        self.root = Path(root)

    @property
    def id_path(self) -> Path:
        return self.root / "torchperiscope-run.txt"

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def stages_dir(self) -> Path:
        return self.root / "stages"

    @property
    def figures_dir(self) -> Path:
        return self.root / "figures"

    @property
    def metrics_path(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def result_path(self) -> Path:
        return self.root / "result.json"

    def marker_path(self, stage: str) -> Path:
        return self.stages_dir / f"{stage}.done.json"

    def is_run_folder(self) -> bool:
        """Whether the folder has ``torchperiscope-run.txt``, or stage markers (older run folders)."""
        return self.id_path.is_file() or any(self.stages_dir.glob("*.done.json"))

    def prepare(self) -> None:
        """Create the folder and its subfolders; an existing folder must be empty or a run folder."""
        if self.root.exists() and not self.root.is_dir():
            raise PeriscopeError(f"{self.root.absolute()}: is a file, not a folder to write the run into")
        if self.root.is_dir() and any(self.root.iterdir()) and not self.is_run_folder():
            raise PeriscopeError(
                f"{self.root.absolute()}: not empty and not a torchperiscope run folder (no "
                f"{self.id_path.name}); refusing to write into it (its config.yaml, metrics.csv and "
                "other files would be overwritten): choose a new or empty folder"
            )
        for d in (self.root, self.stages_dir, self.figures_dir):
            d.mkdir(parents=True, exist_ok=True)
        if not self.id_path.is_file():
            with atomic_open(self.id_path, "w") as f:
                f.write("A torchperiscope run folder: the runner rewrites and removes the files in it.\n")

    def top_files(self) -> dict[str, tuple[int, int, int]]:
        """(inode, size, mtime_ns) of each file at the top of the folder, by name."""
        out = {}
        with os.scandir(self.root) as entries:
            for e in entries:
                if e.is_file(follow_symlinks=False):
                    st = e.stat(follow_symlinks=False)
                    out[e.name] = (st.st_ino, st.st_size, st.st_mtime_ns)
        return out

    def write_json(self, path: Path, data: Any) -> None:
        """Write ``data`` as indented, strict JSON (see :func:`json_ready`), atomically."""
        with atomic_open(path, "w") as f:
            json.dump(json_ready(data, path.name), f, indent=2, allow_nan=False)
            f.write("\n")

    def _marker(self, stage: str) -> dict[str, Any] | None:
        try:
            marker = json.loads(self.marker_path(stage).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return marker if isinstance(marker, dict) else None

    def read_marker(self, stage: str) -> dict[str, Any] | None:
        """The stage's marker, or None when absent, unreadable or pointing at missing files."""
        marker = self._marker(stage)
        return marker if marker is not None and all(f.is_file() for f in self._files(marker)) else None

    def clear_stage(self, stage: str) -> None:
        """Remove a stage's marker (first) and files."""
        marker = self._marker(stage)
        with contextlib.suppress(FileNotFoundError):
            self.marker_path(stage).unlink()
        for f in [] if marker is None else self._files(marker):
            with contextlib.suppress(FileNotFoundError):
                f.unlink()

    def _files(self, marker: dict[str, Any]) -> list[Path]:
        """The files a marker lists: stage files, figures and files the stage wrote itself."""
        names = [*marker.get("files", []), *marker.get("figures", {}).values(), *marker.get("written", [])]
        return [self.root / f for f in names]


class Runner:
    """Run ``stages`` in order in ``folder``, reusing finished ones (see the module docstring).

    Args:
        folder: run folder (created if needed).
        stages: unique names matching ``[A-Za-z0-9_][A-Za-z0-9_.-]*``, not ``config`` or ``run``.
        config: plain, YAML-serialisable config dict (e.g. ``Config.to_dict()``).
        callbacks: hooks; None = ``[PrintProgress()]``, ``[]`` = silent.
        summarize: optional ``fn(context) -> dict`` merged into ``result.json`` after the last
            stage (e.g. the keys a downstream tool reads).
        code: identifies the code the stages run (e.g. a hash of its source); part of every
            fingerprint, so stages another version of the code wrote are recomputed, not reused.
    """

    def __init__(
        self,
        folder: RunFolder | str | Path,
        stages: Sequence[Stage],
        config: Mapping[str, Any],
        callbacks: Sequence[Callback] | None = None,
        summarize: Callable[[dict[str, Any]], Mapping[str, Any]] | None = None,
        code: str = "",
    ) -> None:
        self.summarize = summarize
        self.code = str(code)
        self.folder = folder if isinstance(folder, RunFolder) else RunFolder(folder)
        self.stages = list(stages)
        self.config = dict(config)
        self.callbacks = [PrintProgress()] if callbacks is None else list(callbacks)
        names = [s.name for s in self.stages]
        for name in names:
            if not _NAME.fullmatch(name) or name in _RESERVED:
                raise PeriscopeError(
                    f"stage name {name!r}: expected [A-Za-z0-9_.-] characters, not config or run"
                )
        if len(set(names)) != len(names):
            raise PeriscopeError(f"stages: names must be unique, got {names}")
        files = {path: _file_identity(path) for path in _input_files(self.config)}
        self._fingerprints = {s.name: self._fingerprint(s, files) for s in self.stages}

    def _fingerprint(self, stage: Stage, files: Mapping[str, str]) -> str:
        selected: Any = self.config
        if stage.depends is not None:
            selected = {key: _get_dotted(self.config, key, stage.name) for key in stage.depends}
        inputs = {path: files[path] for path in _input_files(selected)}
        text = json.dumps(
            {"stage": stage.name, "code": self.code, "config": selected, "inputs": inputs},
            sort_keys=True,
            default=str,
        )
        return hashlib.sha256(text.encode()).hexdigest()

    def _reusable(self) -> list[dict[str, Any]]:
        """Markers of the leading stages that can be reused (see the module docstring)."""
        markers: list[dict[str, Any]] = []
        for stage in self.stages:
            marker = self.folder.read_marker(stage.name)
            if (
                marker is None
                or marker.get("fingerprint") != self._fingerprints[stage.name]
                or marker.get("upstream") != [m["id"] for m in markers]
            ):
                break
            markers.append(marker)
        return markers

    def run(self) -> dict[str, Any]:
        """Run or reuse every stage; write and return ``result.json``'s content.

        The result holds ``status``, ``config_hash``, ``seconds`` (this run's wall time), ``folder``
        and ``stages``: per stage ``seconds`` (time of the computation, also when reused),
        ``skipped``, ``values`` (JSON outputs), ``files`` and ``figures`` (relative paths),
        ``warnings`` (messages).
        """
        start = time.perf_counter()
        folder = self.folder
        folder.prepare()
        reused = self._reusable()
        for stage in self.stages[len(reused) :]:
            folder.clear_stage(stage.name)
        with contextlib.suppress(FileNotFoundError):
            folder.result_path.unlink()
        with atomic_open(folder.config_path, "w") as f:
            yaml.safe_dump(self.config, f, sort_keys=False)
        owned = {
            p.name for p in (folder.id_path, folder.config_path, folder.metrics_path, folder.result_path)
        }
        run_id = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        context: dict[str, Any] = {"config": self.config, "run": folder}
        upstream: list[str] = []
        records: dict[str, dict[str, Any]] = {}
        for index, stage in enumerate(self.stages):
            for cb in self.callbacks:
                cb.on_stage_start(self, stage, index)
            skipped = index < len(reused)
            if skipped:
                marker = reused[index]
                outputs = self._load(marker)
                for message in marker.get("warnings", []):
                    warnings.warn(f"{message} (from reused stage {stage.name})", UserWarning, stacklevel=2)
            else:
                before = folder.top_files()
                t0 = time.perf_counter()
                try:
                    with _shown_warnings() as caught:
                        produced = stage.fn(context)
                    seconds = time.perf_counter() - t0
                    written = [
                        n for n, v in folder.top_files().items() if before.get(n) != v and n not in owned
                    ]
                    info = {
                        "fingerprint": self._fingerprints[stage.name],
                        "upstream": upstream,
                        "run": run_id,
                        "seconds": seconds,
                        "warnings": [str(w.message) for w in caught],
                        "written": sorted(written),
                    }
                    outputs, marker = self._save(stage.name, produced, info)
                except BaseException as e:
                    for cb in self.callbacks:
                        cb.on_stage_error(self, stage, e)
                    raise
                self._append_metrics(run_id, stage.name, marker)
            upstream = upstream + [marker["id"]]
            context[stage.name] = outputs
            records[stage.name] = {
                "seconds": marker["seconds"],
                "skipped": skipped,
                "values": marker["values"],
                "files": marker["files"],
                "figures": marker["figures"],
                "warnings": marker.get("warnings", []),
            }
            for cb in self.callbacks:
                cb.on_stage_end(self, stage, records[stage.name])
        config_text = json.dumps(self.config, sort_keys=True, default=str)
        result = {
            "status": "ok",
            "config_hash": hashlib.sha256(config_text.encode()).hexdigest(),
            "code": self.code,
            "seconds": time.perf_counter() - start,
            "folder": str(folder.root),
            "timings": {name: rec["seconds"] for name, rec in records.items()},
            "stages": records,
        }
        if self.summarize is not None:
            result.update(self.summarize(context))
        folder.write_json(folder.result_path, result)
        for cb in self.callbacks:
            cb.on_run_end(self, result)
        return result

    def _save(self, name: str, produced: Any, info: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        """Write a stage's files and marker (``info``: its fingerprint, upstream, run, seconds, ...)."""
        if not isinstance(produced, Mapping):
            raise TypeError(f"stage {name!r}: expected a dict of outputs, got {type(produced).__name__}")
        tensors, arrays, values, figures = {}, {}, {}, {}
        for key, v in produced.items():
            if not isinstance(key, str) or not _NAME.fullmatch(key):
                raise TypeError(f"stage {name!r}: output name {key!r} must match [A-Za-z0-9_.-]+")
            if isinstance(v, torch.Tensor):
                tensors[key] = v
            elif isinstance(v, np.ndarray) and v.dtype != object:
                arrays[key] = v
            elif hasattr(v, "savefig"):
                figures[key] = v
            else:
                values[key] = json_ready(v, f"stage {name!r} output {key!r}")
        folder = self.folder
        written: list[Path] = []
        try:
            if tensors:
                written.append(folder.stages_dir / f"{name}.pt")
                with atomic_open(written[-1]) as f:
                    torch.save({k: t.detach().cpu() for k, t in tensors.items()}, f)
            if arrays:
                written.append(folder.stages_dir / f"{name}.npz")
                with atomic_open(written[-1]) as f:
                    np.savez(f, **arrays)
            figure_files = {}
            for key, fig in figures.items():
                written.append(folder.figures_dir / f"{name}-{key}.png")
                with atomic_open(written[-1]) as f:
                    fig.savefig(f, format="png", dpi=150)
                figure_files[key] = written[-1].relative_to(folder.root).as_posix()
            marker = {
                "id": uuid.uuid4().hex,
                "stage": name,
                **info,
                "finished_at": datetime.now(timezone.utc).isoformat(),
                "values": values,
                "files": [p.relative_to(folder.root).as_posix() for p in written if p.suffix != ".png"],
                "figures": figure_files,
            }
            folder.write_json(folder.marker_path(name), marker)
        except BaseException:
            for p in written:
                with contextlib.suppress(FileNotFoundError):
                    p.unlink()
            raise
        if figures:
            import matplotlib.pyplot as plt

            for fig in figures.values():
                plt.close(fig)
        outputs = {**tensors, **arrays, **values}
        outputs.update({k: folder.root / p for k, p in figure_files.items()})
        return outputs, marker

    def _load(self, marker: dict[str, Any]) -> dict[str, Any]:
        outputs: dict[str, Any] = dict(marker["values"])
        for rel in marker["files"]:
            path = self.folder.root / rel
            if path.suffix == ".pt":
                outputs.update(torch.load(path, map_location="cpu", weights_only=True))
            else:
                with np.load(path, allow_pickle=False) as npz:
                    outputs.update({k: npz[k] for k in npz.files})
        outputs.update({k: self.folder.root / p for k, p in marker["figures"].items()})
        return outputs

    def _append_metrics(self, run_id: str, stage: str, marker: dict[str, Any]) -> None:
        rows = [(k, v) for k, v in marker["values"].items() if _is_number(v)] + [
            ("seconds", marker["seconds"])
        ]
        path = self.folder.metrics_path
        new = not path.exists()
        with open(path, "a", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(["run", "stage", "name", "value"])
            writer.writerows((run_id, stage, k, v) for k, v in rows)


@contextlib.contextmanager
def _shown_warnings() -> Iterator[list[warnings.WarningMessage]]:
    """Record the warnings raised inside (filters apply as usual) and show them on leaving."""
    caught: list[warnings.WarningMessage] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            yield caught
    finally:
        for w in caught:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno, w.file, w.line)


def _input_files(value: Any) -> Iterator[str]:
    """The strings in a config value that are absolute paths of existing files."""
    if isinstance(value, Mapping):
        for v in value.values():
            yield from _input_files(v)
    elif isinstance(value, list | tuple):
        for v in value:
            yield from _input_files(v)
    elif isinstance(value, str) and os.path.isabs(value) and os.path.isfile(value):
        yield value


def _file_identity(path: str) -> str:
    """SHA-256 of the file's content, or its size and mtime when larger than ``_HASH_LIMIT``."""
    st = os.stat(path)
    if st.st_size > _HASH_LIMIT:
        return f"size {st.st_size}, mtime_ns {st.st_mtime_ns}"
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def json_ready(v: Any, where: str = "value", default: Callable[[Any], Any] | None = None) -> Any:
    """``v`` as strict JSON types: numpy scalars unwrapped, tuples as lists, dict keys as strings,
    and non-finite floats (an infinite bound, the PSNR of identical images) as None, since JSON has
    no NaN or infinity. Other types go through ``default`` (e.g. ``str``) or raise a TypeError that
    names ``where``."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if v is None or isinstance(v, str | int | bool):
        return v
    if isinstance(v, Mapping):
        return {str(k): json_ready(x, f"{where}[{k!r}]", default) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_ready(x, f"{where}[{i}]", default) for i, x in enumerate(v)]
    if default is not None:
        return json_ready(default(v), where)
    raise TypeError(
        f"{where}: unsupported type {type(v).__name__} (expected a tensor, array, figure or JSON value)"
    )


def _get_dotted(config: Mapping[str, Any], key: str, stage: str) -> Any:
    node: Any = config
    for part in key.split("."):
        if node is None:
            return None
        if not isinstance(node, Mapping) or part not in node:
            raise PeriscopeError(f"stage {stage!r}: depends on {key!r}, which is not in the config")
        node = node[part]
    return node
