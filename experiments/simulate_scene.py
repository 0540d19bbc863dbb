"""``skyscene simulate scene``: one synthetic image like the report's Figure 4, with its ground truth.

    skyscene simulate scene --seed S --size 128 --out DIR [--noise-sd SD] [--channels 1|3] [--prior TOML]

writes into ``DIR``:

* ``image.png`` -- the image (8-bit grey, or RGB with ``--channels 3``);
* ``image.npy`` -- the same image as float32 in [0, 1], before rounding to 8 bits;
* ``truth.json`` -- the true objects (``experiments.truth_io``: type, x, y, size, angle, [size2], depth,
  colour), front to back;
* ``truth.png`` -- the image with every true object outlined (the same outlines as ``overlay.png``).

The default prior holds circles (radius 4-14) and squares (half side 4-11, any orientation) at about
eight objects per 128 x 128 image, so objects often overlap; ``--prior`` takes any TOML prior.
"""

from __future__ import annotations

import argparse
from functools import lru_cache

import numpy as np

from experiments.cli_support import (UserError, add_common_options, atomic_path, load_prior_or_fail, output_folder,
                                     positive_float, positive_int, save_figure, write_json)

MIN_SIZE = 16
MAX_SIZE = 4096


@lru_cache(maxsize=1)
def default_scene_prior():
    """Circles and squares of several sizes and orientations (Figure 4), ~8 per 128 x 128 image."""
    from model.prior import ScenePrior
    from model.shapes import circle, square

    return ScenePrior(types=(circle(rate=3e-4, radius=(4.0, 14.0)), square(rate=2e-4, half_side=(4.0, 11.0))),
                      capacity=64)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``skyscene simulate scene``."""
    parser.add_argument("--size", type=positive_int, default=128, help="image height and width in pixels (default 128)")
    parser.add_argument("--noise-sd", type=positive_float, default=0.02, help="pixel noise sd (default 0.02)")
    parser.add_argument("--channels", type=int, choices=(1, 3), default=1, help="1 (grey) or 3 (RGB); default 1")
    parser.add_argument("--prior", metavar="TOML", help="scene prior file (default: circles and squares)")
    add_common_options(parser, default_out="scene")


def _validate(args: argparse.Namespace):
    if not MIN_SIZE <= args.size <= MAX_SIZE:
        raise UserError(f"--size must be between {MIN_SIZE} and {MAX_SIZE}, got {args.size}")
    prior = load_prior_or_fail(args.prior) if args.prior else default_scene_prior()
    try:
        prior.check_shape((args.size, args.size))
    except ValueError as err:
        raise UserError(str(err)) from None
    out = output_folder(args.out)
    return prior, out


def truth_figure(image: np.ndarray, objects: list[dict]):
    """The image on skyscene's pixel grid with each true object outlined and numbered."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.overlay_plot import outline

    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(6, 6 * h / w))
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None, vmin=0, vmax=1, extent=(0, w, h, 0),
              interpolation="nearest")
    for i, obj in enumerate(objects):
        pts = outline(obj)
        ax.fill(pts[:, 0], pts[:, 1], fill=False, edgecolor="tab:red", lw=1.2)
        ax.text(obj["x"], obj["y"], str(i), color="yellow", fontsize=7, ha="center", va="center")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(f"{len(objects)} true objects (numbered front to back)")
    return fig


def run(args: argparse.Namespace) -> int:
    """Simulate the scene and write its files (module docstring)."""
    prior, out = _validate(args)

    import jax
    from PIL import Image

    from experiments.truth_io import truth_objects
    from model.scene import num_objects
    from model.simulate import paint, sample_appearance, sample_scene

    shape = (args.size, args.size)
    k_scene, k_colour, k_noise = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    print(f"simulating a {args.size} x {args.size} scene (seed {args.seed})")
    scene = sample_scene(k_scene, prior, shape)
    count = int(num_objects(scene))
    if count >= prior.capacity:
        raise UserError(f"the scene filled all {prior.capacity} object slots; raise capacity in the prior")
    appearance = sample_appearance(k_colour, prior.capacity, args.channels)
    image = np.asarray(paint(k_noise, prior, scene, appearance, shape, args.noise_sd), np.float32)
    objects = truth_objects(prior, scene, np.asarray(appearance.colours))
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "image.png") as tmp:
        Image.fromarray(np.round(image * 255).astype(np.uint8)).save(tmp, format="PNG")
    with atomic_path(out / "image.npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, image)
    write_json(out / "truth.json", {
        "width": args.size, "height": args.size, "seed": args.seed, "noise_sd": args.noise_sd,
        "channels": args.channels, "num_objects": count,
        "background_colour": [float(c) for c in np.asarray(appearance.background)], "objects": objects,
    })
    save_figure(truth_figure(image, objects), out / "truth.png", dpi=110, bbox_inches="tight")
    print(f"wrote image.png, image.npy, truth.json ({count} objects) and truth.png to {out}")
    return 0
