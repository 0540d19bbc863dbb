"""The detection benchmark's report: the default prior's and the simulation prior's calibration tables."""

import numpy as np
import pytest

from experiments.bench_detection import SIMULATION_PRIOR_RUN, calibration, calibration_summary, format_report
from experiments.detection_metrics import ImageMatch


def run_scores(probabilities, real):
    match = ImageMatch(tp=1, fp=0, fn=0, type_correct=1, count_error=0, probabilities=np.array(probabilities),
                       real=np.array(real, bool))
    row = {"precision": 1.0, "recall": 1.0, "f1": 1.0, "f1_all": 1.0, "type_accuracy": 1.0, "count_error": 0.0}
    return {"by_noise": {"0.02": row, "all": row}, "seconds_per_image": 1.0}, [match]


def test_report_prints_both_calibration_tables_with_their_own_gaps():
    default, default_matches = run_scores([0.15, 0.95], [False, True])
    sim, sim_matches = run_scores([0.25, 0.95], [True, True])
    table, gap = calibration(default_matches)
    sim_table, sim_gap = calibration(sim_matches)
    assert gap == pytest.approx(0.15) and sim_gap == pytest.approx(0.75)
    report = {"scenes": 1, "shape": [128, 128], "objects": 2, "occluded_objects": 0, "difficult_objects": 0,
              "settings": {"restarts": [1250]}, "chains_restarted": {"skyscene": 1, SIMULATION_PRIOR_RUN: 2},
              "detectors": {"skyscene": default, SIMULATION_PRIOR_RUN: sim},
              "calibration": table, "calibration_max_gap": gap,
              "calibration_simulation_prior": sim_table, "calibration_simulation_prior_max_gap": sim_gap}
    text = format_report(report)
    assert "calibration (skyscene, default prior" in text and f"calibration ({SIMULATION_PRIOR_RUN}" in text
    assert "largest gap to the diagonal: 0.150" in text and "largest gap to the diagonal: 0.750" in text
    assert sum(line.startswith(SIMULATION_PRIOR_RUN) for line in text.splitlines()) == 2
    assert "skyscene 1, sky@sim 2" in text
    del report["calibration_simulation_prior"]
    assert f"calibration ({SIMULATION_PRIOR_RUN}" not in format_report(report)


def test_report_prints_the_same_runs_frequency_tables():
    default, default_matches = run_scores([0.15, 0.95], [False, True])
    table, gap = calibration(default_matches)
    freq_table, freq_gap = calibration(run_scores([0.35, 0.95], [False, True])[1])
    report = {"scenes": 1, "shape": [128, 128], "objects": 2, "occluded_objects": 0, "difficult_objects": 0,
              "settings": {"restarts": []}, "chains_restarted": {"skyscene": 0},
              "detectors": {"skyscene": default}, "calibration": table, "calibration_max_gap": gap,
              "calibration_frequency": {"sky-freq": {"table": freq_table, "max_gap": freq_gap,
                                                     "summary": calibration_summary(freq_table)}}}
    text = format_report(report)
    assert "calibration (sky-freq: the same run" in text
    assert "largest gap to the diagonal: 0.150" in text and "largest gap to the diagonal: 0.350" in text
