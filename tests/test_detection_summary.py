"""Label-invariant posterior summary: known clusters, label switching, partial existence, type mixtures."""

import math

import numpy as np
import pytest

from kernels.detection_summary import (detection_record, detections_document, summarise_detections,
                                       summarise_scene_posterior)
from model import ScenePrior, circle, square

TYPES = ["circle", "square"]
PERIODS = [0.0, math.pi / 2]
CAPACITY = 8


def pack(draws, rng, capacity=CAPACITY):
    """Per-draw object lists -> compacted slot arrays, slots shuffled per draw (label switching);
    inactive slots hold junk that the summary must ignore."""
    s = len(draws)
    out = {name: rng.uniform(-50, 50, size=(s, capacity)) for name in ("x", "y", "size", "size2", "angle", "depth")}
    out["kind"] = rng.integers(0, 2, size=(s, capacity))
    out["num_objects"] = np.array([len(d) for d in draws])
    for i, objs in enumerate(draws):
        for slot, j in enumerate(rng.permutation(len(objs))):
            kind, x, y, size, angle = objs[j]
            out["kind"][i, slot], out["x"][i, slot], out["y"][i, slot] = kind, x, y
            out["size"][i, slot] = out["size2"][i, slot] = size
            out["angle"][i, slot] = angle
    return out


def known_posterior(num_draws=400):
    """Five objects: A, B always; C in half the draws; D a 3:1 circle/square mixture; E with wrapping angle.

    Offsets are +-0.3 in blocks of four draws, so every residue class mod 4 is balanced and the exact
    means are the centres below, the exact population sds 0.3.
    """
    draws = []
    for d in range(num_draws):
        e = 0.3 if (d // 4) % 2 == 0 else -0.3
        objs = [(0, 20 + e, 30 - e, 5 + e, 0.0),
                (1, 60 - e, 40 + e, 8 + e, 0.3 + e / 3)]
        if d % 2 == 0:
            objs.append((0, 90 + e, 90 + e, 6 + e, 1.0))
        objs.append((0, 40 + e, 80 - e, 6 + e, 0.0) if d % 4 != 3 else (1, 40 + e, 80 - e, 5.3 + e, 0.2))
        objs.append((1, 100 + e, 20, 7 + e, e / 3 % (math.pi / 2)))
        draws.append(objs)
    return draws


def find(summary, x, y):
    best = min(summary.detections, key=lambda d: (d.x - x) ** 2 + (d.y - y) ** 2)
    assert abs(best.x - x) < 1 and abs(best.y - y) < 1
    return best


def test_known_clusters_give_exact_probabilities_means_and_sds():
    rng = np.random.default_rng(1)
    samples = pack(known_posterior(), rng)
    summary = summarise_detections(samples, TYPES, PERIODS)
    assert len(summary.detections) == 5
    a, b, c, d, e = (find(summary, *xy) for xy in ((20, 30), (60, 40), (90, 90), (40, 80), (100, 20)))
    for det in (a, b, e):
        assert det.probability == 1.0
    assert c.probability == 0.5 and d.probability == 1.0
    assert a.type == "circle" and a.type_probabilities == {"circle": 1.0, "square": 0.0}
    assert b.type == "square" and b.type_probabilities == {"circle": 0.0, "square": 1.0}
    assert d.type == "circle" and d.type_probabilities == {"circle": 0.75, "square": 0.25}
    np.testing.assert_allclose([a.x, a.y, a.size], [20, 30, 5], atol=1e-9)
    np.testing.assert_allclose([a.x_sd, a.y_sd, a.size_sd], [0.3, 0.3, 0.3], atol=1e-9)
    np.testing.assert_allclose([c.x, c.y, c.size, c.x_sd], [90, 90, 6, 0.3], atol=1e-9)
    # size comes from the most probable type's members only; x, y from all members
    np.testing.assert_allclose([d.x, d.y, d.size, d.size_sd, d.x_sd], [40, 80, 6, 0.3, 0.3], atol=1e-9)
    # circles have no angle; squares' circular mean angle, modulo pi/2
    assert a.angle == 0.0 and a.angle_sd == 0.0
    assert b.angle == pytest.approx(0.3, abs=1e-9)
    assert b.angle_sd == pytest.approx(math.sqrt(-2 * math.log(math.cos(4 * 0.1))) / 4, rel=1e-6)
    wrapped = (e.angle + math.pi / 4) % (math.pi / 2) - math.pi / 4
    assert abs(wrapped) < 1e-9 and 0 <= e.angle < math.pi / 2
    assert summary.count_distribution == {"0": 0.0, "1": 0.0, "2": 0.0, "3": 0.0, "4": 0.5, "5": 0.5}
    assert summary.count_mean == 4.5 and summary.num_draws == 400
    # sorted by decreasing probability
    probs = [det.probability for det in summary.detections]
    assert probs == sorted(probs, reverse=True)


def test_leading_chain_axes_are_flattened_and_record_fields_are_exact():
    rng = np.random.default_rng(2)
    flat = pack(known_posterior(), rng)
    chains = {k: v.reshape(4, 100, *v.shape[1:]) for k, v in flat.items()}
    summary = summarise_detections(chains, TYPES, PERIODS)
    assert summary.num_draws == 400 and len(summary.detections) == 5
    record = detection_record(summary.detections[0])
    assert list(record) == ["type", "x", "y", "size", "angle", "probability", "type_probabilities",
                            "x_sd", "y_sd", "size_sd"]
    assert all(isinstance(record[k], float) for k in ("x", "y", "size", "angle", "probability"))


def test_chain_probabilities_are_each_chains_fraction_of_draws():
    # object C (90, 90) of known_posterior is in the even draws: with 4 chains of 100 consecutive draws
    # each chain holds it in half its draws; an object only chain 2 holds has probability 1/4
    rng = np.random.default_rng(3)
    draws = known_posterior()
    for d in range(200, 300):
        draws[d] = draws[d] + [(0, 10.0, 110.0, 4.0, 0.0)]
    flat = pack(draws, rng)
    summary = summarise_detections({k: v.reshape(4, 100, *v.shape[1:]) for k, v in flat.items()}, TYPES, PERIODS)
    assert find(summary, 90, 90).chain_probabilities == pytest.approx((0.5, 0.5, 0.5, 0.5))
    lone = find(summary, 10, 110)
    assert lone.chain_probabilities == pytest.approx((0.0, 0.0, 1.0, 0.0)) and lone.probability == pytest.approx(0.25)
    assert all(np.mean(d.chain_probabilities) == pytest.approx(d.probability) for d in summary.detections)
    # flat draws are one chain
    assert find(summarise_detections(flat, TYPES, PERIODS), 10, 110).chain_probabilities == pytest.approx((0.25,))


def test_random_jitter_and_random_existence_recover_empirical_fractions():
    # 10 objects on a grid 20 px apart with posterior sd 0.5 px, each present in a random subset of draws;
    # the clustering must put every sample back with its own object
    rng = np.random.default_rng(3)
    centres = [(15 + 20 * i, 15 + 20 * j) for i in range(5) for j in range(2)]
    p_exist = rng.uniform(0.05, 1.0, size=len(centres))
    s = 300
    present = rng.uniform(size=(s, len(centres))) < p_exist
    draws = [[(0, cx + rng.normal(0, 0.5), cy + rng.normal(0, 0.5), 5 + rng.normal(0, 0.2), 0.0)
              for (cx, cy), here in zip(centres, row) if here] for row in present]
    samples = pack(draws, rng, capacity=12)
    summary = summarise_detections(samples, TYPES, PERIODS)
    assert len(summary.detections) == len(centres)
    for k, (cx, cy) in enumerate(centres):
        det = find(summary, cx, cy)
        assert det.probability == present[:, k].mean()
        assert det.num_members == present[:, k].sum()
    counts = present.sum(axis=1)
    assert summary.count_mean == pytest.approx(counts.mean())
    for k, p in summary.count_distribution.items():
        assert p == pytest.approx(np.mean(counts == int(k)))


def test_overlapping_objects_of_different_size_stay_apart():
    # a small disc on top of a big one (same centre): the size term in the cost separates them
    rng = np.random.default_rng(4)
    draws = [[(0, 50.0, 50.0, 15.0, 0.0), (0, 50.0 + rng.normal(0, 0.3), 50.0, 3.0, 0.0)] for _ in range(50)]
    summary = summarise_detections(pack(draws, rng), TYPES, PERIODS)
    sizes = sorted(d.size for d in summary.detections)
    assert len(sizes) == 2 and sizes[0] == pytest.approx(3.0) and sizes[1] == pytest.approx(15.0)


def test_stacked_copies_within_a_draw_count_once():
    """A copy stacked behind an object of the same draw (within ``COPY_GATE``) merges into it -- one detection
    that exists in every draw, with the front copy's size -- while an object seen as a wide ring behind a
    smaller one, and the same copies with ``merge_copies=False``, stay two detections."""
    draws, depths = [], []
    for d in range(40):
        objs = [(0, 50.0, 50.0, 8.0, 0.0), (0, 20.0, 20.0, 8.0, 0.0), (0, 20.0, 20.0, 12.0, 0.0)]
        depth = [0.2, 0.3, 0.6]
        if d % 4:  # a copy behind the first object in 3 of 4 draws
            objs.append((1, 50.4, 50.3, 8.6, 0.0))
            depth.append(0.5)
        draws.append(objs)
        depths.append(depth)
    samples = pack(draws, np.random.default_rng(6))
    # pack shuffles the slots: put each draw's depths where its objects went
    for i, objs in enumerate(draws):
        for slot in range(len(objs)):
            j = next(k for k, o in enumerate(objs) if (o[1], o[2], o[3]) == (samples["x"][i, slot],
                                                                             samples["y"][i, slot],
                                                                             samples["size"][i, slot]))
            samples["depth"][i, slot] = depths[i][j]
    merged = summarise_detections(samples, TYPES, PERIODS)
    assert len(merged.detections) == 3
    here = find(merged, 50, 50)
    assert here.probability == 1.0 and here.size == pytest.approx(8.0) and here.type == "circle"
    assert sorted(d.size for d in merged.detections if d.x < 30) == pytest.approx([8.0, 12.0])
    assert merged.count_mean == pytest.approx(3.75)  # the count stays the model's, copies included
    apart = summarise_detections(samples, TYPES, PERIODS, merge_copies=False)
    assert len(apart.detections) == 4
    assert sorted(d.probability for d in apart.detections if d.x > 30) == pytest.approx([0.75, 1.0])


def test_min_probability_and_empty_posterior():
    rng = np.random.default_rng(5)
    samples = pack(known_posterior(), rng)
    summary = summarise_detections(samples, TYPES, PERIODS, min_probability=0.75)
    assert len(summary.detections) == 4 and summary.count_mean == 4.5
    empty = pack([[] for _ in range(10)], rng)
    none = summarise_detections(empty, TYPES, PERIODS)
    assert none.detections == [] and none.count_distribution == {"0": 1.0} and none.count_mean == 0.0


def test_prior_wrapper_and_bad_arguments():
    rng = np.random.default_rng(6)
    samples = pack(known_posterior(40), rng)
    prior = ScenePrior(types=(circle(rate=1e-3, radius=(3, 10)), square(rate=1e-3, half_side=(3, 10))),
                       capacity=CAPACITY)
    summary = summarise_scene_posterior(samples, prior)
    assert {d.type for d in summary.detections} == {"circle", "square"}
    with pytest.raises(ValueError, match="gate"):
        summarise_detections(samples, TYPES, PERIODS, gate=0.0)
    bad = dict(samples, num_objects=samples["num_objects"] + CAPACITY)
    with pytest.raises(ValueError, match="num_objects"):
        summarise_detections(bad, TYPES, PERIODS)


def test_detections_document_has_the_contract_fields():
    import json

    summary = summarise_detections(pack(known_posterior(40), np.random.default_rng(7)), TYPES, PERIODS)
    doc = detections_document(summary, (120, 160), {"rhat_count": 1.0, "ess_count": 400.0})
    assert list(doc) == ["width", "height", "count_distribution", "count_mean", "objects", "diagnostics"]
    assert doc["width"] == 160 and doc["height"] == 120 and len(doc["objects"]) == 5
    assert doc["count_distribution"]["5"] == 0.5
    json.dumps(doc, allow_nan=False)


def test_member_slots_and_centres_point_at_each_detections_members():
    rng = np.random.default_rng(4)
    samples = pack(known_posterior(), rng)
    summary = summarise_detections(samples, TYPES, PERIODS)
    assert summary.member_slots.shape == (5, 400) and summary.centres.shape == (5, 3)
    for det, members, centre in zip(summary.detections, summary.member_slots, summary.centres):
        draws = np.nonzero(members >= 0)[0]
        assert draws.size / 400 == det.probability == det.frequency
        slots = members[draws]
        assert np.all(slots < samples["num_objects"][draws])
        np.testing.assert_allclose(samples["x"][draws, slots].mean(), det.x, atol=1e-9)
        np.testing.assert_allclose(centre, [samples[n][draws, slots].mean() for n in ("x", "y", "size")],
                                   atol=1e-9)


def test_a_member_hidden_in_a_draw_does_not_count_for_its_detection():
    """``scene_sites``' ``visible`` is the owner map's pixel count per compacted slot (front objects hide back
    ones), and an object sample showing no pixel in its draw is no member: a disc hidden behind a bigger one
    in half the draws exists in all of them but is seen, so reported, in the other half only."""
    import jax
    import jax.numpy as jnp

    from kernels.rjmcmc import scene_sites
    from kernels.scene_state import MoveContext, init_state
    from model.render import owner_map
    from model.scene import scene_from_lists

    prior = ScenePrior(types=(circle(rate=1e-3, radius=(2, 12)), square(rate=1e-3, half_side=(2, 12))),
                       capacity=CAPACITY)
    image = jnp.zeros((40, 40), jnp.float32)
    scenes = [scene_from_lists(CAPACITY, [0, 0, 1], [12.0, 12.3, 30.0], [12.0, 12.0, 30.0], [8.0, 3.0, 4.0],
                               depth=[0.2, d, 0.5]) for d in (0.1, 0.9)]  # the small disc in front, then behind
    spread = np.array([3, 4, 0, 5, 1, 6, 2, 7])  # the objects in slots 2, 4, 6: the sites must compact the counts
    scenes = [type(sc)(*(field[spread] for field in sc)) for sc in scenes]
    sites_of = jax.jit(lambda scene: (scene_sites(prior, init_state(MoveContext(prior, image, (40, 40)), scene)),
                                      owner_map(prior, scene, (40, 40))))
    draws = []
    for scene in scenes:
        sites, owner = sites_of(scene)
        owner = np.asarray(owner)
        np.testing.assert_array_equal(np.asarray(sites["visible"])[:3], [(owner == j).sum() for j in (2, 4, 6)])
        draws.append({k: np.asarray(v) for k, v in sites.items()})
    assert draws[0]["visible"][1] > 0 and draws[1]["visible"][1] == 0
    samples = {k: np.stack([draws[i % 2][k] for i in range(20)]) for k in draws[0]}
    seen = summarise_detections(samples, TYPES, PERIODS)
    assert sorted(d.probability for d in seen.detections) == [0.5, 1.0, 1.0]
    assert find(seen, 12.3, 12.0).size == pytest.approx(3.0)
    every = summarise_detections(samples, TYPES, PERIODS, min_visible=0)
    assert [d.probability for d in every.detections] == [1.0, 1.0, 1.0]
    assert seen.count_mean == every.count_mean == 3.0  # the count distribution stays the model's
