"""``overlay.png``: the image with its detections outlined, and the posterior occupancy map beside it.

Left panel: the image (grey or RGB) drawn on skyscene's pixel grid -- ``imshow`` with extent
``(0, W, H, 0)``, so pixel ``(r, c)`` covers ``[c, c + 1] x [r, r + 1]`` and its centre is
``(c + 0.5, r + 0.5)``, the same coordinates as the detections. Each detection is outlined with its own
shape (a circle of its radius, a square of its half side turned by its angle, ...): the outline's
points are ``centre + R(angle) (u, v)`` for ``(u, v)`` on the shape's boundary in its own frame, the
same map the model's inside-test inverts, so the drawing is exactly the set the likelihood used. The
outline's colour and opacity show the existence probability (colour bar); objects of probability >=
``LABEL_PROBABILITY`` get their probability written beside them.

Right panel: the occupancy map, ``P(pixel covered by some object | image)``, on [0, 1].
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from experiments.cli_support import save_figure

LABEL_PROBABILITY = 0.5
MIN_DRAWN_PROBABILITY = 0.05
"""Detections less probable than this are not outlined (the occupancy map still shows them)."""
OUTLINE_POINTS = 96


def outline(detection: Mapping) -> np.ndarray:
    """``(n, 2)`` boundary points ``(x, y)`` of a detection's shape in image coordinates.

    Circles and ellipses are sampled along ``(size cos t, size2 sin t)``; squares and rectangles are
    their four corners ``(+-size, +-size2)``. An unknown type is drawn as a circle of radius ``size``.
    """
    kind = detection["type"]
    s = float(detection["size"])
    s2 = float(detection.get("size2", s))
    if kind in ("square", "rectangle"):
        uv = np.array([[-s, -s2], [s, -s2], [s, s2], [-s, s2]])
    else:
        t = np.linspace(0.0, 2.0 * math.pi, OUTLINE_POINTS, endpoint=False)
        if kind != "ellipse":
            s2 = s
        uv = np.stack([s * np.cos(t), s2 * np.sin(t)], axis=1)
    a = float(detection.get("angle", 0.0))
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return uv @ rot.T + np.array([float(detection["x"]), float(detection["y"])])


def plot_overlay(image: np.ndarray, detections: Sequence[Mapping], occupancy: np.ndarray, path: str | Path,
                 *, title: str | None = None, min_probability: float = MIN_DRAWN_PROBABILITY,
                 dpi: int = 120) -> None:
    """Write the overlay figure to ``path`` (atomically; format from the suffix).

    Parameters
    ----------
    image : ``(H, W)`` grey or ``(H, W, 3)`` colour, values in [0, 1].
    detections : ``detections.json`` objects (``type, x, y, size, angle, probability``; ``size2``
        optional for two-size types).
    occupancy : ``(H, W)`` posterior probability that each pixel is covered by an object.
    min_probability : detections below this existence probability are not outlined.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Polygon

    image = np.asarray(image, float)
    occupancy = np.asarray(occupancy, float)
    height, width = image.shape[:2]
    if occupancy.shape != (height, width):
        raise ValueError(f"occupancy has shape {occupancy.shape}, the image is {(height, width)}")
    extent = (0, width, height, 0)
    aspect = width / height
    fig, (left, right) = plt.subplots(1, 2, figsize=(2 * 4.8 * min(max(aspect, 0.5), 2.0) + 1.6, 4.8),
                                      constrained_layout=True)
    if image.ndim == 2:
        left.imshow(image, cmap="gray", vmin=0.0, vmax=1.0, extent=extent, interpolation="nearest")
    else:
        left.imshow(np.clip(image, 0.0, 1.0), extent=extent, interpolation="nearest")
    cmap = plt.get_cmap("plasma")
    norm = Normalize(0.0, 1.0)
    # least probable first, so confident outlines are drawn on top
    drawn = [d for d in detections if float(d["probability"]) >= min_probability]
    for det in sorted(drawn, key=lambda d: float(d["probability"])):
        p = float(det["probability"])
        colour = cmap(norm(p))
        left.add_patch(Polygon(outline(det), closed=True, fill=False, edgecolor=colour,
                               linewidth=0.8 + 1.2 * p, alpha=0.35 + 0.65 * p))
        if p >= LABEL_PROBABILITY:
            left.text(float(det["x"]), float(det["y"]), f"{p:.2f}", color=colour, fontsize=6,
                      ha="center", va="center")
    left.set_xlim(0, width)
    left.set_ylim(height, 0)
    left.set_title(f"{len([d for d in detections if float(d['probability']) >= 0.5])} detections "
                   f"with probability >= 0.5", fontsize=9)
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=left, shrink=0.8, label="existence probability")
    shown = right.imshow(occupancy, cmap="viridis", vmin=0.0, vmax=1.0, extent=extent, interpolation="nearest")
    right.set_title("occupancy: P(pixel covered by an object)", fontsize=9)
    fig.colorbar(shown, ax=right, shrink=0.8)
    for ax in (left, right):
        ax.set_xlabel("x (column, px)")
        ax.set_ylabel("y (row, px)")
    if title:
        fig.suptitle(title, fontsize=10)
    save_figure(fig, path, dpi=dpi)
