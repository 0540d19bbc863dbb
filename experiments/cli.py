"""The ``skyscene`` command line. Each sub-command lives in its own experiment module.

A sub-command module provides ``add_arguments(parser)`` and ``run(args) -> int``; it is imported only
when its command runs. A user's error is raised as ``UserError`` (commands convert the ``ValueError``
of prior validation into one) and ends in one ``skyscene <command>: error: ...`` line and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from experiments.cli_support import UserError

# command -> (module, one-line help). "simulate" has sub-commands of its own.
COMMANDS: dict[str, tuple[str, str]] = {
    "interval": ("experiments.interval_1d", "the report's 1-D interval study (§4.1, Figures 2-3)"),
    "detect": ("experiments.detect", "detect objects in one image (PNG/JPEG/.npy)"),
    "track": ("experiments.track", "track the aircraft and map objects over a frame sequence"),
    "demo": ("experiments.demo", "the main job on embedded defaults: fly, map, pick a landing site"),
}
SIMULATE: dict[str, tuple[str, str]] = {
    "scene": ("experiments.simulate_scene", "draw a synthetic scene with truth.json"),
    "flight": ("experiments.simulate_flight", "simulate a flight: frames and truth.json"),
}


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage dump) and exit 2."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_command(subparsers, name: str, module: str, help_text: str) -> None:
    parser = subparsers.add_parser(name, help=help_text, description=help_text)
    parser.set_defaults(_module=module)
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name != module:
            raise
        parser.set_defaults(_missing=True)
        return
    mod.add_arguments(parser)


def build_parser() -> argparse.ArgumentParser:
    """The full parser (imports every command module to learn its options)."""
    parser = OneLineParser(prog="skyscene", description="Bayesian scene understanding for a downward camera.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name, (module, help_text) in COMMANDS.items():
        _add_command(sub, name, module, help_text)
    sim = sub.add_parser("simulate", help="synthetic data: 'simulate scene' or 'simulate flight'",
                         description="Synthetic data with ground truth.")
    sim_sub = sim.add_subparsers(dest="what", metavar="WHAT", parser_class=OneLineParser)
    sim_sub.required = True
    for name, (module, help_text) in SIMULATE.items():
        _add_command(sim_sub, name, module, help_text)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``skyscene`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"skyscene {args.command}" + (f" {args.what}" if getattr(args, "what", None) else "")
    if getattr(args, "_missing", False):
        print(f"{prog}: error: this command is not available yet in this version", file=sys.stderr)
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except UserError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
