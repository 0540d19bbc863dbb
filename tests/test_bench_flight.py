"""experiments.bench_flight's per-object trace (``map_trace``) on a hand-made map."""

import numpy as np

from experiments.bench_flight import map_trace
from model.scene import Scene

SHAPE = (96, 96)


def _obj(x, y, size, probability=1.0, frames=(0,)):
    return {"type": "circle", "x": x, "y": y, "size": size, "angle": 0.0, "probability": probability,
            "visible_frames": list(frames)}


def _world(xs):
    n = len(xs)
    return Scene(kind=np.zeros(n, np.int32), x=np.array([x for x, _ in xs], np.float32),
                 y=np.array([y for _, y in xs], np.float32), size=np.full(n, 4.0, np.float32),
                 size2=np.full(n, 4.0, np.float32), angle=np.zeros(n, np.float32), depth=np.full(n, 0.5, np.float32),
                 active=np.ones(n, bool))


def test_trace_names_the_false_positive_the_miss_and_when_the_error_appeared():
    poses = np.array([[48.0, 48.0, 0.0], [50.0, 48.0, 0.0], [52.0, 48.0, 0.0]])
    estimates = poses + np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0], [0.0, 0.0, 0.01]])
    truth = [_obj(30.0, 40.0, 5.0, frames=(0, 1, 2)), _obj(70.0, 60.0, 4.0, frames=(0, 1, 2)),
             _obj(300.0, 300.0, 4.0, frames=())]
    # the first truth found, a fragment beside it (a false positive), the second truth missed
    objects = [_obj(30.2, 40.1, 5.0), _obj(33.0, 41.0, 3.0, probability=0.9), _obj(10.0, 10.0, 3.0, probability=0.3)]
    best_maps = [_world([(30.0, 40.0)]), _world([(30.0, 40.0), (33.2, 41.0)])]
    trace = map_trace(objects, truth, poses, estimates, SHAPE, best_maps)
    assert trace["pose_error"] == [0.0, 0.5, 0.0]
    assert abs(trace["heading_error_deg"][2] - np.degrees(0.01)) < 1e-3
    found = {row["index"]: row["found"] for row in trace["truth"]}
    assert found == {0: True, 1: False}  # the unseen third object is not listed
    (fp,) = trace["false_positives"]  # the 0.3-probability detection is not in the map
    assert fp["nearest_truth"] == 0 and fp["nearest_truth_found"] and fp["probability"] == 0.9
    assert fp["first_frame_in_best_map"] == 2 and fp["truth_in_view_then"] == 1.0


def test_true_world_slots_keeps_the_objects_some_frame_can_see():
    """The oracle's true world (``true_world_slots``): objects whose disc misses every frame are dropped,
    the others keep their marks in the first slots; more than the capacity is an error."""
    import pytest

    from experiments.bench_flight import true_world_slots
    from experiments.simulate_flight import default_flight_prior
    from experiments.track import filter_config

    config = filter_config(default_flight_prior(), SHAPE, 4)
    poses = np.array([[48.0, 48.0, 0.0], [52.0, 48.0, 0.1]])
    world = _world([(30.0, 40.0), (99.5, 48.0), (200.0, 48.0), (48.0, -3.0)])  # the third misses both frames
    kept = true_world_slots(config, world, poses)
    assert kept.active.tolist() == [True, True, True, False]
    assert np.allclose(kept.x[:3], [30.0, 99.5, 48.0]) and np.allclose(kept.y[:3], [40.0, 48.0, -3.0])
    with pytest.raises(ValueError):
        true_world_slots(filter_config(default_flight_prior(), SHAPE, 2), world, poses)
