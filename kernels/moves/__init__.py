"""Reversible-jump moves (report §3.1), one module each; each module's builder returns a pure
``move(key, state, scale) -> (state, info)`` closed over a ``MoveContext``."""
