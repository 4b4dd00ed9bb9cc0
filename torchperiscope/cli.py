"""The ``torchperiscope`` command line.

::

    torchperiscope run CONFIG [--set KEY=VALUE ...] [--out DIR] [--print-config]
    torchperiscope reconstruct PHOTO --config CONFIG --out DIR [--ambient FRAME] [--flat FLAT]
        [--truth IMAGE] [--set ...]
    torchperiscope simulate CONFIG --scene IMAGE --out PHOTO.npy [--set ...]
    torchperiscope crb CONFIG [--out DIR] [--set ...]

Every command takes ``--set`` (dotted overrides, values read as YAML), ``--print-config`` (print
the resolved config as YAML and exit) and ``--debug`` (traceback on errors). Command-line values
are folded into the config before validation: ``--out DIR`` sets ``output.dir``, ``reconstruct``'s
PHOTO sets ``photo.path`` (FRAME ``photo.ambient``, FLAT ``photo.flat``, IMAGE ``photo.truth``),
``simulate``'s IMAGE (a path or ``builtin:NAME``) sets ``simulate.scene`` (creating the section with
defaults when absent). The physics lives in ``torchperiscope.pipeline`` (imported only when a
command runs), whose functions return a dict; its ``"report"`` entry, when present, is the path
printed on success.

Exit status: 0 success, 2 bad input (config, overrides, files: ``PeriscopeError`` or YAML errors),
1 other I/O errors (``OSError``), 130 interrupted; errors are one line on stderr,
``torchperiscope: error: <message>``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import traceback
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from torchperiscope import __version__
from torchperiscope._checks import PeriscopeError
from torchperiscope.config import Config, load_config

__all__ = ["build_parser", "main"]

PROG = "torchperiscope"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (subcommands ``run``, ``reconstruct``, ``simulate``, ``crb``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set solver.lam=0.02 (repeatable; VALUE is YAML)",
    )
    common.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    common.add_argument("--debug", action="store_true", help="show the traceback on errors")

    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Occlusion-based computational periscopy: see around a corner from a photo of a wall.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "run", parents=[common], help="simulate (if configured) or load the photo, then reconstruct"
    )
    p.add_argument("config", type=Path, metavar="CONFIG")
    p.add_argument("--out", type=_path, metavar="DIR", help="run folder (default: output.dir)")
    p.set_defaults(func=_run)

    p = sub.add_parser("reconstruct", parents=[common], help="recover the hidden scene from a photo")
    p.add_argument("photo", type=Path, metavar="PHOTO")
    p.add_argument("--config", type=Path, required=True, metavar="CONFIG")
    p.add_argument("--out", type=_path, required=True, metavar="DIR", help="run folder")
    p.add_argument(
        "--ambient",
        type=Path,
        metavar="FRAME",
        help="ambient frame: the same camera and exposure with the hidden scene dark, subtracted",
    )
    p.add_argument(
        "--flat",
        type=Path,
        metavar="FLAT",
        help="flat-field frame: the same lens, aperture and focus on a uniform target; divides the photo",
    )
    p.add_argument(
        "--truth",
        type=Path,
        metavar="IMAGE",
        help="what the hidden scene showed (scaled per channel into the photo's units), for PSNR / SSIM",
    )
    p.set_defaults(func=_reconstruct)

    p = sub.add_parser("simulate", parents=[common], help="render a synthetic photo of the wall")
    p.add_argument("config", type=Path, metavar="CONFIG")
    p.add_argument("--scene", required=True, metavar="IMAGE", help="scene image path or builtin:NAME")
    p.add_argument("--out", type=_path, required=True, metavar="PHOTO.npy", help="photo file to write")
    p.set_defaults(func=_simulate)

    p = sub.add_parser("crb", parents=[common], help="Cramér–Rao bound on the occluder position")
    p.add_argument("config", type=Path, metavar="CONFIG")
    p.add_argument("--out", type=_path, metavar="DIR", help="run folder (default: output.dir)")
    p.set_defaults(func=_crb)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        with warnings.catch_warnings():
            if not args.debug:  # one line per warning, not the source line that raised it
                warnings.showwarning = _show_warning
            return args.func(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except (PeriscopeError, yaml.YAMLError, OSError) as e:
        if args.debug:
            traceback.print_exc()
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 1 if isinstance(e, OSError) else 2
    except Exception as e:  # a bug or an unforeseen input: still one line (--debug for the traceback)
        if args.debug:
            traceback.print_exc()
        print(
            f"{PROG}: error: internal {type(e).__name__}: {' '.join(str(e).split())} "
            "(rerun with --debug for the traceback)",
            file=sys.stderr,
        )
        return 1


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    kind = "warning" if issubclass(category, UserWarning) else category.__name__
    print(f"{PROG}: {kind}: {' '.join(str(message).split())}", file=sys.stderr if file is None else file)


def _path(text: str) -> Path:
    """An ``--out`` path: not blank (which would mean the working folder)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("expected a path, got ''")
    return Path(text)


def _quoted(value: Any) -> str:
    """A YAML scalar that reads back as exactly ``str(value)`` (JSON strings are YAML)."""
    return json.dumps(str(value))


def _config(args: argparse.Namespace, *extra: str) -> Config:
    return load_config(args.config, [*args.overrides, *extra])


def _print_config(cfg: Config) -> int:
    sys.stdout.write(cfg.dump_yaml())
    return 0


def _pipeline() -> Any:
    return importlib.import_module("torchperiscope.pipeline")


def _done(result: Any, default: Path) -> int:
    report = result.get("report", default) if isinstance(result, dict) else default
    if isinstance(result, dict) and "occluder_position" in result:
        print(f"{PROG}: {_outcome(result)}")
    print(f"{PROG}: report: {report}")
    return 0


def _outcome(result: dict) -> str:
    """One line of what a run found: the occluder's position and its bound, the errors against a
    known truth, and how many warnings the stages gave (all in result.json)."""
    pos = ", ".join(f"{v:.4f}" for v in result["occluder_position"][:3])
    text = f"occluder at ({pos}) m"
    std = (result.get("pose_crb") or {}).get("std_m")
    if std:
        text += " ± " + " / ".join(f"{1e3 * v:.1f}" for v in std) + " mm (1 sd)"
    m = result.get("metrics") or {}
    if m.get("occluder_error_m") is not None:
        text += f", {1e3 * m['occluder_error_m']:.2f} mm from the truth"
    if m.get("psnr") is not None:
        text += f"; scene {m['psnr']:.2f} dB PSNR against the truth"
    said = sum(len(st.get("warnings", [])) for st in (result.get("stages") or {}).values())
    return text + (f"; {said} warning{'s' * (said != 1)} above" if said else "")


def _run(args: argparse.Namespace) -> int:
    cfg = _config(args, *([f"output.dir={_quoted(args.out)}"] if args.out else []))
    if args.print_config:
        return _print_config(cfg)
    if cfg.simulate is None and cfg.photo.path is None:
        raise PeriscopeError(
            f"{args.config}: photo.path: expected a photo to reconstruct or a simulate section"
        )
    out = Path(cfg.output.dir)
    return _done(_pipeline().run(cfg, out), out)


def _reconstruct(args: argparse.Namespace) -> int:
    frame = [f"photo.ambient={_quoted(args.ambient)}"] if args.ambient else []
    frame += [f"photo.flat={_quoted(args.flat)}"] if args.flat else []
    frame += [f"photo.truth={_quoted(args.truth)}"] if args.truth else []
    # the photo replaces the simulation: its section is dropped before validation (a scene image
    # or photo_resolution meant for simulating must not block reconstructing a photograph)
    photo = [f"photo.path={_quoted(args.photo)}", f"output.dir={_quoted(args.out)}", "simulate=null"]
    cfg = _config(args, *photo, *frame)
    if args.print_config:
        return _print_config(cfg)
    out = Path(cfg.output.dir)
    return _done(_pipeline().reconstruct(Path(cfg.photo.path), cfg, out), out)


def _simulate(args: argparse.Namespace) -> int:
    cfg = _config(args, f"simulate.scene={_quoted(args.scene)}")
    if args.print_config:
        return _print_config(cfg)
    _pipeline().simulate(cfg, Path(cfg.simulate.scene), args.out)
    print(f"{PROG}: photo: {args.out}")
    return 0


def _crb(args: argparse.Namespace) -> int:
    cfg = _config(args, *([f"output.dir={_quoted(args.out)}"] if args.out else []))
    if args.print_config:
        return _print_config(cfg)
    out = Path(cfg.output.dir)
    return _done(_pipeline().crb(cfg, out), out)
