"""Shared command-line plumbing: user errors, atomic output files, argument types, common options.

A user's mistake (a missing file, a NaN pixel, a nonsense prior value) must end in one clear line and a
non-zero exit, never a traceback, and must never leave a partial output file: outputs are written to a
temporary name beside their target and renamed into place only when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


class UserError(Exception):
    """A problem with the user's input; the CLI prints its message on one line and exits 2."""


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error delete it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp makes the file private (0600); outputs get the usual permissions under the user's umask.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


def save_figure(fig: Any, path: str | Path, **kwargs: Any) -> None:
    """Save a matplotlib figure atomically (format from ``path``'s suffix) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", **kwargs)
    plt.close(fig)


def _bounded_number(convert, minimum: float, strict: bool, what: str):
    """An argparse type converting with ``convert`` and requiring ``value > minimum`` (``>=`` unless
    ``strict``), finite."""

    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text}")
        if value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {text}")
        return value

    parse.__name__ = what.replace(" ", "_")
    return parse


positive_int = _bounded_number(int, 1, False, "a positive integer")
"""argparse type: an integer >= 1."""
non_negative_int = _bounded_number(int, 0, False, "a non-negative integer")
"""argparse type: an integer >= 0."""
positive_float = _bounded_number(float, 0.0, True, "a positive number")
"""argparse type: a finite number > 0."""


def add_common_options(parser: argparse.ArgumentParser, default_out: str) -> None:
    """Every command takes ``--seed`` and ``--out DIR``."""
    parser.add_argument("--seed", type=non_negative_int, default=0, help="PRNG seed (default 0)")
    parser.add_argument("--out", default=default_out, metavar="DIR", help=f"output folder (default {default_out})")


def load_prior_or_fail(path: str | Path):
    """``ScenePrior.from_toml`` with its ``ValueError`` turned into a ``UserError``."""
    from model.prior import ScenePrior

    try:
        return ScenePrior.from_toml(path)
    except ValueError as err:
        raise UserError(str(err)) from None


def output_folder(text: str | Path) -> Path:
    """``--out`` as a ``Path``; a ``UserError`` if it exists and is not a directory (created later, on write)."""
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} exists and is not a directory")
    return out
