"""The demo's animation: frame by frame, the camera image, the particle cloud, the growing map and the
crash-landing choice, as an animated GIF (matplotlib draws, pillow writes; no ffmpeg).

Each animation frame has two panels:

* left, the world (world coordinates, DESIGN.md): the map as the heaviest particle holds it so far --
  its objects coloured by type on open ground, ground no frame has shown yet in grey -- with the true
  objects' outlines (dotted), the true trajectory, the estimated one, every particle's position (the
  cloud; an inset magnifies it around the weighted mean, with the true position), the current frame's
  footprint and the landing discs;
* right, the current camera frame with the posterior expected landing cost laid over it and the two
  chosen discs (Bayes: solid green; CVaR, risk-averse: dashed orange).

One figure is drawn once and its artists updated per frame, so an animation frame costs one canvas
draw.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from experiments.cli_support import atomic_path
from model.flight import frame_outline

# Class colours of the map: object types (in the prior's order; more types cycle), open ground, unseen.
TYPE_COLOURS = ("#2e7d32", "#b23a2e", "#6a3d9a", "#1f78b4")
GROUND_COLOUR = "#efe6cf"
UNSEEN_COLOUR = "#9e9e9e"


def class_colours(num_types: int) -> np.ndarray:
    """``(M + 2, 3)`` RGB in [0, 1]: one colour per object type, then open ground, then unseen."""
    from matplotlib.colors import to_rgb

    names = [TYPE_COLOURS[m % len(TYPE_COLOURS)] for m in range(num_types)] + [GROUND_COLOUR, UNSEEN_COLOUR]
    return np.array([to_rgb(c) for c in names])


def animation_images(frames: np.ndarray, map_classes: np.ndarray, world_box: Sequence[float], type_names: Sequence[str],
                     snapshots: Sequence[Mapping], truth: Mapping | None, max_cost: float) -> list:
    """One PIL image per snapshot.

    Parameters
    ----------
    frames : (T, H, W) camera frames in [0, 1].
    map_classes : (T, Hb, Wb) int map classes over ``world_box`` per frame (``0..M-1`` object types,
        ``M`` open ground, ``M + 1`` unseen), one world pixel per map pixel.
    world_box : ``(x0, y0, x1, y1)`` of the map.
    type_names : the prior's type names (legend).
    snapshots : per frame ``{"t", "particles": (N, 2) world positions, "pose": (3,) mean pose,
        "landing": track.json-style landing record, "cost_map": (H + 2m, W + 2m)}``.
    truth : the flight's truth.json (``poses``, ``objects``) or ``None``.
    max_cost : top of the cost colour scale.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from PIL import Image

    from experiments.overlay_plot import outline
    from experiments.track import draw_landing_choice

    num_types = len(type_names)
    colours = class_colours(num_types)
    h, w = frames.shape[1:3]
    x0, y0, x1, y1 = world_box
    fig, (ax_map, ax_cam) = plt.subplots(1, 2, figsize=(10.4, 4.8), dpi=80, layout="constrained")
    map_im = ax_map.imshow(colours[map_classes[0]], extent=(x0, x1, y1, y0), interpolation="nearest")
    if truth is not None:
        for o in truth.get("objects", []):
            pts = outline(o)
            ax_map.plot(np.r_[pts[:, 0], pts[:1, 0]], np.r_[pts[:, 1], pts[:1, 1]], color="black", lw=0.7, ls=":")
        true_path = np.array([[p["x"], p["y"]] for p in truth["poses"]])
        ax_map.plot(true_path[:, 0], true_path[:, 1], color="tab:red", lw=1, ls="--", label="true path")
    (est_line,) = ax_map.plot([], [], color="tab:blue", lw=1.5, label="estimated path")
    cloud = ax_map.scatter([], [], s=4, color="navy", alpha=0.5, label="particles", zorder=3)
    (foot,) = ax_map.plot([], [], color="tab:blue", lw=1)
    ax_map.set_xlim(x0, x1)
    ax_map.set_ylim(y1, y0)
    ax_map.set_xticks([])
    ax_map.set_yticks([])
    handles = [Patch(color=colours[m], label=n) for m, n in enumerate(type_names)]
    handles += [Patch(color=colours[num_types], label="open ground"),
                Patch(color=colours[num_types + 1], label="unseen")]
    ax_map.legend(handles=handles + [est_line, cloud], loc="lower left", fontsize=7, framealpha=0.8, ncol=2)
    # The pose posterior is a fraction of a pixel wide: an inset shows the cloud around its mean.
    ax_cloud = ax_map.inset_axes((0.70, 0.70, 0.28, 0.28))
    zoom_cloud = ax_cloud.scatter([], [], s=5, color="navy", alpha=0.5)
    (zoom_true,) = ax_cloud.plot([], [], "x", color="tab:red", ms=7, mew=2)
    ax_cloud.axhline(0, color="gray", lw=0.5)
    ax_cloud.axvline(0, color="gray", lw=0.5)
    ax_cloud.set_xlim(-1.5, 1.5)
    ax_cloud.set_ylim(1.5, -1.5)
    ax_cloud.set_xticks([-1, 0, 1])
    ax_cloud.set_yticks([-1, 0, 1])
    ax_cloud.tick_params(labelsize=6, pad=1)
    ax_cloud.set_title("particles - mean (px); x = truth", fontsize=6, pad=2)
    true_poses = None if truth is None else np.array([[p["x"], p["y"]] for p in truth["poses"]])
    cam_im = ax_cam.imshow(frames[0], cmap="gray", vmin=0, vmax=1, extent=(0, w, h, 0), interpolation="nearest")
    m = snapshots[0]["landing"]["margin"]
    cost_im = ax_cam.imshow(snapshots[0]["cost_map"], cmap="YlOrRd", vmin=0, vmax=max_cost, alpha=0.45,
                            extent=(-m, w + m, h + m, -m), interpolation="nearest")
    fig.colorbar(cost_im, ax=ax_cam, shrink=0.75, label="posterior expected landing cost")
    ax_cam.set_xlim(-m, w + m)
    ax_cam.set_ylim(h + m, -m)
    ax_cam.set_xticks([])
    ax_cam.set_yticks([])
    images = []
    path = []
    for snap in snapshots:
        t, landing = snap["t"], snap["landing"]
        path.append(snap["pose"][:2])
        map_im.set_data(colours[map_classes[t]])
        est = np.array(path)
        est_line.set_data(est[:, 0], est[:, 1])
        cloud.set_offsets(snap["particles"])
        zoom_cloud.set_offsets(snap["particles"] - snap["pose"][:2])
        if true_poses is not None:
            zoom_true.set_data([true_poses[t, 0] - snap["pose"][0]], [true_poses[t, 1] - snap["pose"][1]])
        foot.set_data(*frame_outline(snap["pose"], (h, w)))
        cam_im.set_data(frames[t])
        cost_im.set_data(snap["cost_map"])
        added = len(ax_map.patches), len(ax_cam.patches), len(ax_map.lines), len(ax_cam.lines)
        draw_landing_choice(ax_map, landing, frame_coordinates=False)
        draw_landing_choice(ax_cam, landing)
        ax_map.set_title(f"map so far (heaviest particle), frame {t}", fontsize=10)
        ax_cam.set_title(f"camera + landing cost: E {landing['expected_cost']:.2f}, "
                         f"P(obstacle) {landing['obstacle_probability']:.2f}", fontsize=10)
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
        # The landing discs change every frame: remove the ones just drawn.
        for ax, n_patch, n_line in ((ax_map, added[0], added[2]), (ax_cam, added[1], added[3])):
            for artist in list(ax.patches)[n_patch:] + list(ax.lines)[n_line:]:
                artist.remove()
    plt.close(fig)
    return images


def write_gif(path: str | Path, images: Sequence, frame_ms: int = 250, hold_ms: int = 1500) -> None:
    """An endlessly looping GIF of ``images`` (``frame_ms`` each, the last held ``hold_ms``), atomically."""
    durations = [frame_ms] * (len(images) - 1) + [hold_ms]
    palette = [im.convert("P", palette=1, colors=128) for im in images]  # 1 = Image.Palette.ADAPTIVE
    with atomic_path(path) as tmp:
        palette[0].save(tmp, format="GIF", save_all=True, append_images=palette[1:], duration=durations, loop=0,
                        optimize=False, disposal=1)
