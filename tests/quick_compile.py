"""Cheaper XLA compilation for tests whose cost is compiling the flight filter, not running it.

The flight filter's frame-0 and step programs take 35-40 s each to compile at XLA's default CPU
optimisation and 7-12 s each with most optimisations off (measured on this 2-core machine), while
the tests run them for a few frames of 8 particles, where the slower code costs under a second.
``quick_compile`` switches JAX's ``jax_disable_most_optimizations`` flag on for a test module (XLA
backend optimisation level 0, no expensive LLVM passes: what ``tests/sharding_worker.py`` sets through
``XLA_FLAGS``) and restores it afterwards. The programs compute the same functions; only float
rounding of fused operations may differ from a default compilation, and every comparison in these
tests is between runs of one process, or within tolerances.

Use it as a module-scoped, autouse fixture::

    quick = pytest.fixture(scope="module", autouse=True)(quick_compile)
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

import jax

FLAG = "jax_disable_most_optimizations"


@contextmanager
def _most_optimisations_disabled(value: bool) -> Iterator[None]:
    """``jax_disable_most_optimizations`` set to ``value`` while the scope lasts, then restored."""
    before = bool(jax.config.read(FLAG))
    jax.config.update(FLAG, value)
    try:
        yield
    finally:
        jax.config.update(FLAG, before)


def quick_compile() -> Iterator[None]:
    """Compile with most XLA optimisations off while the caller's scope lasts (a generator fixture)."""
    with _most_optimisations_disabled(True):
        yield


def full_optimisations() -> AbstractContextManager[None]:
    """XLA's default optimisations inside a ``quick_compile`` scope, for a small program whose long run
    (thousands of MCMC steps) costs more than its compilation: ``with full_optimisations(): run(...)``."""
    return _most_optimisations_disabled(False)
