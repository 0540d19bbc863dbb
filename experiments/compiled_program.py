"""A jitted function compiled ahead of time with chosen XLA compiler options, once per argument signature.

``jax.jit`` compiles with XLA's default options; the detector's start-up path (``experiments.greedy_start``'s
search programs, ``experiments.sequential_sampler``'s chunk program) pays its compilations on every cold
run, and compiling with fewer optimisations is the cheaper trade there. ``jit(f).lower(*args).compile(
compiler_options=...)`` gives such a program but only for the exact shapes it was lowered with, so the
compiled programs are kept per signature: the arguments' tree structure and every leaf's shape and dtype.
A signature may be given by arrays or by ``jax.ShapeDtypeStruct`` specs (a program compiled ahead from
specs serves the later call with arrays of those shapes).
"""

from __future__ import annotations

from typing import Any, Callable, Hashable, Mapping

import jax
import numpy as np


def signature(args: tuple) -> Hashable:
    """The compiled-program key of ``args``: ``(tree structure, ((shape, dtype), ...))`` over the leaves,
    the same for an array and for a ``jax.ShapeDtypeStruct`` of its shape and dtype."""
    leaves, tree = jax.tree_util.tree_flatten(args)

    def spec(x):
        if hasattr(x, "shape") and hasattr(x, "dtype"):
            return tuple(x.shape), np.dtype(x.dtype)
        return np.shape(x), np.result_type(x)

    return tree, tuple(spec(x) for x in leaves)


class CompiledProgram:
    """``fn`` (jitted here) compiled with ``compiler_options`` (``None``: XLA's defaults) once per
    :func:`signature` of its arguments; calling it runs the program compiled for the arguments.

    Parameters
    ----------
    fn : the function; ``jitted`` is ``jax.jit(fn)``.
    compiler_options : XLA options for ``Compiled`` programs, e.g. ``{"xla_backend_optimization_level": 0}``.
    """

    def __init__(self, fn: Callable, compiler_options: Mapping[str, Any] | None = None):
        self.jitted = jax.jit(fn)
        self.compiler_options = None if compiler_options is None else dict(compiler_options)
        self._compiled: dict[Hashable, Callable] = {}

    def compiled_for(self, *args) -> Callable | None:
        """The program already compiled for ``args``' signature, else ``None``."""
        return self._compiled.get(signature(args))

    def compile(self, *args) -> Callable:
        """The program for ``args`` (arrays or shape specs), compiled now unless it already was."""
        key = signature(args)
        if key not in self._compiled:
            self._compiled[key] = self.jitted.lower(*args).compile(compiler_options=self.compiler_options)
        return self._compiled[key]

    def __call__(self, *args):
        return self.compile(*args)(*args)
