"""Scoring detections: rasterised IoU against closed forms, matching, scores, calibration."""

import math

import numpy as np
import pytest

from experiments.detection_metrics import (aggregate, calibration_error, calibration_table, evaluate_image,
                                           expected_calibration_error, iou_matrix, match_objects, pooled_bins,
                                           wilson_interval)


def disc(x, y, r, p=1.0):
    return {"type": "circle", "x": x, "y": y, "size": r, "probability": p}


def square(x, y, s, angle=0.0, p=1.0):
    return {"type": "square", "x": x, "y": y, "size": s, "angle": angle, "probability": p}


def disc_iou(r, d):
    inter = 2 * r * r * math.acos(d / (2 * r)) - d / 2 * math.sqrt(4 * r * r - d * d)
    return inter / (2 * math.pi * r * r - inter)


def test_iou_matches_closed_forms():
    truth = [disc(10, 10, 5), square(40, 40, 5), disc(70, 70, 6)]
    pred = [disc(13, 10, 5), square(40, 40, 5, math.pi / 4), disc(40, 40, 5), disc(70, 70, 4)]
    iou = iou_matrix(pred, truth)
    assert iou.shape == (4, 3)
    assert iou[0, 0] == pytest.approx(disc_iou(5, 3), abs=0.01)
    # a square and its 45-degree turn: the intersection is a regular octagon of area 8 (sqrt 2 - 1) s^2
    octagon = 8 * (math.sqrt(2) - 1)
    assert iou[1, 1] == pytest.approx(octagon / (8 - octagon), abs=0.01)
    # the inscribed disc of a square: pi r^2 / (2r)^2
    assert iou[2, 1] == pytest.approx(math.pi / 4, abs=0.01)
    assert iou[3, 2] == pytest.approx(16 / 36, abs=0.01)
    # far-apart pairs are exactly 0; the matrix is symmetric under swapping the roles
    assert iou[0, 1] == 0.0 and iou[0, 2] == 0.0
    np.testing.assert_allclose(iou_matrix(truth, pred), iou.T, atol=1e-6)


def test_square_angle_uses_the_models_rotation_convention():
    # a 2:1 rectangle turned by pi/2 is the same set as its transpose
    rect = {"type": "rectangle", "x": 20, "y": 20, "size": 6, "size2": 3, "angle": math.pi / 2}
    tall = {"type": "rectangle", "x": 20, "y": 20, "size": 3, "size2": 6, "angle": 0.0}
    assert iou_matrix([rect], [tall])[0, 0] == pytest.approx(1.0, abs=0.01)
    with pytest.raises(ValueError, match="unknown object type"):
        iou_matrix([{"type": "blob", "x": 0, "y": 0, "size": 1}], [disc(0, 0, 1)])


def test_matching_prefers_count_then_probability():
    truth = [disc(20, 20, 6), disc(50, 20, 6)]
    # a confident and a weak duplicate of the first object, and a miss on the second (IoU < 0.5)
    pred = [disc(20.5, 20, 6, p=0.1), disc(20.2, 20, 6, p=0.95), disc(55, 20, 6, p=0.9)]
    matches = match_objects(pred, truth)
    assert matches == [(1, 0)]


def test_evaluate_image_and_aggregate_count_everything():
    truth = [disc(20, 20, 6), square(60, 20, 6), disc(20, 60, 5), square(60, 60, 5)]
    pred = [disc(20, 20, 6, p=0.9),              # TP, right type
            disc(60, 20, 6.5, p=0.8),            # TP, wrong type (disc on a square)
            square(20, 60, 4.5, p=0.7),          # TP (IoU ~ 0.8), wrong type
            disc(90, 90, 5, p=0.6),              # FP
            disc(60, 60, 5, p=0.2)]              # below threshold: not scored, but real for calibration
    result = evaluate_image(pred, truth)
    assert (result.tp, result.fp, result.fn, result.type_correct, result.count_error) == (3, 1, 1, 1, 0)
    np.testing.assert_array_equal(result.real, [True, True, True, False, True])
    np.testing.assert_allclose(result.probabilities, [0.9, 0.8, 0.7, 0.6, 0.2])
    empty = evaluate_image([], truth)
    assert (empty.tp, empty.fp, empty.fn, empty.count_error) == (0, 0, 4, -4)
    scores = aggregate([result, empty])
    assert scores.tp == 3 and scores.fp == 1 and scores.fn == 5 and scores.num_images == 2
    assert scores.precision == pytest.approx(0.75) and scores.recall == pytest.approx(3 / 8)
    assert scores.f1 == pytest.approx(2 * 0.75 * 0.375 / 1.125)
    assert scores.type_accuracy == pytest.approx(1 / 3)
    assert scores.mean_abs_count_error == pytest.approx(2.0)
    perfect = aggregate([evaluate_image([], [])])
    assert perfect.precision == 1.0 and perfect.recall == 1.0 and perfect.f1 == 1.0


def test_calibration_table_bins_and_fractions():
    probs = np.array([0.05, 0.15, 0.15, 0.55, 0.95, 0.95, 0.95, 1.0])
    real = np.array([False, False, True, True, True, True, False, True])
    table = calibration_table(probs, real, num_bins=10)
    assert len(table) == 10 and table[0]["bin_lo"] == 0.0 and table[-1]["bin_hi"] == 1.0
    assert [r["count"] for r in table] == [1, 2, 0, 0, 0, 1, 0, 0, 0, 4]
    assert table[1]["fraction_real"] == 0.5 and table[1]["mean_probability"] == pytest.approx(0.15)
    assert table[2]["fraction_real"] is None
    assert table[9]["fraction_real"] == 0.75 and table[9]["mean_probability"] == pytest.approx(0.9625)
    assert calibration_error(table) == pytest.approx(0.45)
    # standard errors under calibration: sqrt(sum p (1 - p)) / n
    assert table[1]["se_calibrated"] == pytest.approx(np.sqrt(2 * 0.15 * 0.85) / 2)
    assert table[1]["se_observed"] == pytest.approx(np.sqrt(0.25 / 2))
    assert table[9]["se_calibrated"] == pytest.approx(np.sqrt(3 * 0.95 * 0.05) / 4)
    assert [r["beyond_2se"] for r in table] == [False, False, None, None, None, False, None, None, None, True]
    with pytest.raises(ValueError):
        calibration_table(probs, real[:-1])


def test_calibration_standard_error_matches_calibrated_spread():
    """Detections that are real with exactly their probability: the gap over its standard error is ~N(0, 1)
    per bin (sd within 4 MCSE of 1; a gap beyond 2 se in ~4.6% of bins)."""
    rng = np.random.default_rng(0)
    z = []
    for _ in range(200):
        probs = rng.uniform(size=400)
        table = calibration_table(probs, rng.uniform(size=400) < probs, num_bins=10)
        z += [(r["fraction_real"] - r["mean_probability"]) / r["se_calibrated"] for r in table if r["count"] > 20]
    z = np.asarray(z)
    assert abs(z.std() - 1.0) < 4 / np.sqrt(2 * z.size)
    beyond = np.mean(np.abs(z) > 2)
    assert abs(beyond - 0.0455) < 4 * np.sqrt(0.0455 * 0.9545 / z.size)


def test_wilson_interval_matches_its_formula_and_stays_in_the_unit_interval():
    lo, hi = wilson_interval(3, 10)
    f, z = 0.3, 1.959964
    centre = (f + z * z / 20) / (1 + z * z / 10)
    half = z * math.sqrt(f * (1 - f) / 10 + z * z / 400) / (1 + z * z / 10)
    assert (lo, hi) == pytest.approx((centre - half, centre + half))
    assert wilson_interval(0, 4)[0] == 0.0 and 0.4 < wilson_interval(0, 4)[1] < 0.6  # f = 0 still has width
    assert wilson_interval(5, 5)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        wilson_interval(0, 0)


def test_ece_and_pooled_middle_bins():
    """ECE is the count-weighted mean gap; the middle bins pool counts, mean probabilities and reals."""
    p = np.array([0.05, 0.05, 0.15, 0.25, 0.25, 0.95])
    real = np.array([False, False, True, False, False, True])
    table = calibration_table(p, real, num_bins=10)
    assert expected_calibration_error(table) == pytest.approx((2 * 0.05 + 0.85 + 2 * 0.25 + 0.05) / 6)
    mid = pooled_bins(table, 0.1, 0.9)
    assert mid["count"] == 3 and mid["mean_probability"] == pytest.approx(0.65 / 3)
    assert mid["fraction_real"] == pytest.approx(1 / 3)
    assert (mid["wilson_lo"], mid["wilson_hi"]) == pytest.approx(wilson_interval(1, 3))
    assert table[2]["wilson_lo"] is not None and table[5]["wilson_lo"] is None
    assert pooled_bins(calibration_table(np.array([0.95]), np.array([True])))["count"] == 0
