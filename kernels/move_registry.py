"""The kernel's move names and their builders.

``SceneRJMCMC(moves=("location", "birth_death", ...))`` looks every name up here. A builder module is
imported only when its move is asked for, so a move whose module is missing or broken fails alone, with
its name in the error. ``adapts_scale`` says whether warm-up should tune the move's ``scale`` towards a
target acceptance rate (Metropolis-Hastings moves with a proposal width); slice moves always "accept"
and moves without a width ignore ``scale``.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable, NamedTuple

from kernels.scene_state import Move, MoveContext


class MoveSpec(NamedTuple):
    """Where a move's builder lives.

    module : the module under ``kernels.moves``.
    builder : the builder function's name in that module.
    adapts_scale : whether warm-up adapts the move's ``scale``.
    """

    module: str
    builder: str
    adapts_scale: bool


MOVES: dict[str, MoveSpec] = {
    "location": MoveSpec("location", "build_location_move", True),
    "grid": MoveSpec("grid_search", "build_grid_search_move", False),
    "slice_location": MoveSpec("slice", "build_slice_location_move", False),
    "slice_size": MoveSpec("slice", "build_slice_size_move", False),
    "slice_angle": MoveSpec("slice", "build_slice_angle_move", False),
    "resize": MoveSpec("resize", "build_resize_move", True),
    "rotate": MoveSpec("rotate", "build_rotate_move", True),
    "depth_swap": MoveSpec("depth_swap", "build_depth_swap_move", False),
    "birth_death": MoveSpec("birth_death", "build_birth_death_move", False),
    "birth_death_data": MoveSpec("birth_death", "build_data_driven_birth_death_move", False),
    "birth_death_fit": MoveSpec("fitted_objects", "build_fitted_birth_death_move", False),
    "replace": MoveSpec("fitted_objects", "build_replace_move", False),
    "split_merge_fit": MoveSpec("fitted_objects", "build_fitted_split_merge_move", False),
    "replace_local": MoveSpec("local_refit", "build_local_replace_move", False),
    "split_merge_pair": MoveSpec("local_refit", "build_pair_split_merge_move", False),
    "split_merge_close": MoveSpec("local_refit", "build_close_pair_split_merge_move", False),
    "split_merge": MoveSpec("split_merge", "build_split_merge_move", False),
    "morph": MoveSpec("morph", "build_morph_move", False),
}


def move_builder(name: str) -> Callable[..., Move]:
    """The builder of move ``name`` (imports its module now). ``KeyError`` for an unknown name."""
    if name not in MOVES:
        raise KeyError(f"unknown move {name!r}; known moves: {', '.join(MOVES)}")
    spec = MOVES[name]
    try:
        module = importlib.import_module(f"kernels.moves.{spec.module}")
    except ImportError as err:
        raise ImportError(f"move {name!r}: cannot import kernels.moves.{spec.module}: {err}") from err
    return getattr(module, spec.builder)


def build_move(name: str, ctx: MoveContext, **options: Any) -> Move:
    """Build move ``name`` for ``ctx`` with the builder's static ``options``."""
    return move_builder(name)(ctx, **options)
