"""Reference positions of the 24 coins in ``skimage.data.coins()`` (303 x 384 grey), for scoring.

Each coin is a disc ``(x, y, radius)`` in skyscene's pixel coordinates (x the column, y the row,
pixel ``(r, c)`` centred at ``(c + 0.5, r + 0.5)``). How they were made: the circular Hough transform
(``experiments.classical_detectors.hough_circles``, radii 15-35, the 24 strongest peaks) located the 24
coins; each was then refined by segmenting a window around it (Otsu threshold of the window, binary
opening, holes filled, the component under the Hough centre) and taking the component's centroid and
equal-area radius ``sqrt(area / pi)``. For two dim coins (row 1 column 5, row 3 column 5) the window's
Otsu threshold cut the coin short, so a fixed threshold of 0.35 was used. All 24 were checked by eye on
an overlay. Coins are not perfect discs (worn edges), so the positions are good to about 1-2 px: ample
for matching at IoU >= 0.5, which tolerates a centre offset of ~0.3 radius (6 px here).
"""

from __future__ import annotations

COINS_SHAPE = (303, 384)
"""``(H, W)`` of ``skimage.data.coins()``."""

COINS: tuple[tuple[float, float, float], ...] = (
    (44.3, 54.9, 20.5),
    (101.0, 56.2, 18.3),
    (155.7, 51.5, 22.7),
    (216.3, 52.3, 21.0),
    (276.1, 52.8, 20.1),
    (333.8, 44.4, 28.0),
    (45.4, 124.9, 20.2),
    (102.7, 126.1, 18.7),
    (154.1, 127.8, 18.6),
    (206.1, 123.7, 19.1),
    (271.2, 119.3, 24.3),
    (337.2, 125.8, 18.7),
    (43.9, 197.4, 18.6),
    (102.2, 195.8, 21.5),
    (154.5, 198.2, 19.2),
    (213.0, 193.7, 23.3),
    (274.8, 193.6, 21.4),
    (348.0, 186.7, 31.4),
    (46.1, 260.6, 27.8),
    (114.2, 266.0, 20.9),
    (172.5, 261.6, 26.9),
    (244.6, 263.8, 23.7),
    (301.2, 263.7, 25.1),
    (358.6, 268.4, 21.7),
)
"""``(x, y, radius)`` of each coin, row by row, left to right."""


def coin_objects() -> list[dict]:
    """The coins as ``detections.json``-style objects (type circle), for ``experiments.detection_metrics``."""
    return [{"type": "circle", "x": x, "y": y, "size": r, "angle": 0.0} for x, y, r in COINS]
