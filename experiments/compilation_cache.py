"""JAX's persistent compilation cache for the commands: a second run of the same shapes skips compilation.

Compiling is most of a first run's time (the detector's sampler: one copy of the window engine per move; the
flight filter's step and the final map stage); the programs depend only on the prior, the shapes and the
settings, so a later run with the same ones loads them from disk instead. The cache changes no result (the
same executables run). ``skyscene detect``, ``skyscene track`` and the coins experiment turn it on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

CACHE_ENV = "SKYSCENE_COMPILATION_CACHE"
"""Environment variable naming the compilation cache folder (``compilation_cache_dir``)."""


def compilation_cache_dir(environ: Mapping[str, str] | None = None) -> Path | None:
    """Where compiled programs are kept between runs: ``$SKYSCENE_COMPILATION_CACHE`` if set (``""``,
    ``"0"`` or ``"off"`` turn the cache off), else ``$XDG_CACHE_HOME/skyscene/jax`` (``~/.cache`` by
    default)."""
    import os

    environ = os.environ if environ is None else environ
    chosen = environ.get(CACHE_ENV)
    if chosen is not None:
        return None if chosen.strip().lower() in ("", "0", "off", "no", "false") else Path(chosen).expanduser()
    base = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "skyscene" / "jax"


def enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache in ``compilation_cache_dir()``.

    Programs that took at least a second to compile are kept (module docstring). An unusable folder just
    leaves the cache off.
    """
    import jax

    folder = compilation_cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return folder
