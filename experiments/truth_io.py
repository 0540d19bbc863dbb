"""``truth.json`` of a simulated scene: the true objects in the fields of ``detections.json``.

    {"width", "height", "seed", "noise_sd", "channels", "num_objects", "background_colour",
     "objects": [{"type", "x", "y", "size", "angle", ["size2"], "depth", "colour"}]}

Objects are listed front to back (increasing depth); ``size2`` only for two-size types (rectangle,
ellipse), as in DESIGN.md's detection fields. ``read_truth_objects`` gives them back for scoring.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.prior import ScenePrior
from model.scene import Scene


def object_order(scene: Scene) -> np.ndarray:
    """Slot indices of the active objects, front to back (the order of ``truth_objects``)."""
    active = np.flatnonzero(np.asarray(scene.active))
    return active[np.argsort(np.asarray(scene.depth)[active], kind="stable")]


def truth_objects(prior: ScenePrior, scene: Scene, colours: np.ndarray | None = None) -> list[dict]:
    """The active objects of ``scene`` as records, front to back."""
    records = []
    for i in object_order(scene):
        kind = prior.types[int(scene.kind[i])]
        rec = {"type": kind.name, "x": float(scene.x[i]), "y": float(scene.y[i]), "size": float(scene.size[i]),
               "angle": float(scene.angle[i])}
        if kind.has_size2:
            rec["size2"] = float(scene.size2[i])
        rec["depth"] = float(scene.depth[i])
        if colours is not None:
            rec["colour"] = [float(c) for c in np.asarray(colours)[i]]
        records.append(rec)
    return records


def read_truth_objects(path: str | Path) -> list[dict]:
    """The ``objects`` list of a ``truth.json`` file."""
    return json.loads(Path(path).read_text())["objects"]
