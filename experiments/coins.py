"""The coins photograph: ``skyscene detect`` with ``--types circle`` and default settings on a real image.

``skimage.data.coins()`` (303 x 384 grey, bundled with scikit-image) shows 24 coins on a darker, unevenly
lit background. The detector runs exactly as ``skyscene detect coins.png --types circle`` would: default
prior scaled to the image (its uneven background subtracted as a smooth mesh estimate and what is left
modelled by background tiles, ``--background auto``),
default chains, warm-up and draws -- no per-image tuning. Detections with probability >= 0.5 are matched to
the 24 reference coins (``experiments.coins_truth``) at IoU >= 0.5 (``experiments.detection_metrics``).

Run ``python -m experiments.coins [--out DIR] [--json]``; it writes the detector's outputs
(``detections.json``, ``overlay.png``, ``trace.png``, ``posterior.nc``, ``diagnostics.txt``) and
``coins.json`` (coins found, false positives, seconds) into ``DIR`` and prints the result.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from experiments.cli_support import write_json


def coins_image() -> np.ndarray:
    """``skimage.data.coins()`` as float32 values in [0, 1]."""
    from skimage import data

    return (np.asarray(data.coins(), np.float64) / 255.0).astype(np.float32)


def run_coins(out: Path, *, seed: int = 0, progress: bool = True, chains: int | None = None,
              warmup: int | None = None, draws: int | None = None, replicas: int | None = None) -> dict:
    """Detect circles on the coins photograph, write the outputs into ``out``, and score them."""
    from experiments import detect
    from experiments.coins_truth import coin_objects
    from experiments.detection_metrics import evaluate_image

    start = time.perf_counter()  # the prior, background, start, compilation, sampling and summaries
    image = coins_image()
    prepared, prior = detect.prepare(image, types=("circle",))
    result = detect.detect(prepared, prior, seed=seed, progress=progress,
                           chains=chains or detect.DEFAULT_CHAINS, warmup=warmup if warmup is not None else
                           detect.DEFAULT_WARMUP, draws=draws or detect.DEFAULT_DRAWS,
                           replicas=replicas or detect.DEFAULT_REPLICAS)
    seconds = time.perf_counter() - start
    truth = coin_objects()
    match = evaluate_image(result.document["objects"], truth)
    detect.write_outputs(out, image, result, source="skimage.data.coins()")
    summary = {
        "coins": len(truth), "found": match.tp, "false_positives": match.fp, "missed": match.fn,
        "detections_p_ge_0.5": match.tp + match.fp, "count_mean": result.document["count_mean"],
        "seconds": seconds, "chains": result.diagnostics["num_chains"],
        "warmup": result.diagnostics["num_warmup"], "draws": result.diagnostics["num_draws"],
        "rhat_count": result.diagnostics["rhat_count"], "warnings": result.diagnostics["warnings"],
        "target_met": bool(match.tp >= 23 and match.fp <= 1 and seconds < 120.0),
    }
    write_json(out / "coins.json", summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command line of the coins experiment."""
    parser = argparse.ArgumentParser(prog="python -m experiments.coins", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="coins_out", metavar="DIR", help="output folder (default coins_out)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args(argv)
    from experiments.compilation_cache import enable_compilation_cache

    enable_compilation_cache()  # as skyscene detect does
    summary = run_coins(Path(args.out), seed=args.seed)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"coins found {summary['found']}/{summary['coins']}, false positives {summary['false_positives']}, "
              f"{summary['seconds']:.1f} s (chains {summary['chains']}, warm-up {summary['warmup']}, "
              f"draws {summary['draws']}); target (>= 23 found, <= 1 FP, < 120 s): "
              f"{'met' if summary['target_met'] else 'NOT met'}")
        for w in summary["warnings"]:
            print(f"WARNING: {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
