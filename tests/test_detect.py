"""Tests of ``skyscene detect``: end to end on a small simulated image, and every kind of bad input."""

import json
import math

import numpy as np
import pytest

from experiments import compilation_cache, detect
from experiments.cli import main
from scene_cases import disc_and_square_image

CONTRACT_KEYS = {"width", "height", "count_distribution", "count_mean", "objects", "diagnostics"}
OBJECT_KEYS = {"type", "x", "y", "size", "angle", "probability", "type_probabilities", "x_sd", "y_sd", "size_sd"}
OUTPUTS = {"detections.json", "overlay.png", "trace.png", "posterior.nc", "diagnostics.txt"}
# a small mixture keeps the one compilation of this test cheap; the default mixture is the same code path
FAST = ["--chains", "2", "--warmup", "40", "--draws", "30", "--moves", "birth_death_data:3,location:3,resize:1"]


def _scene_image(tmp_path):
    """A 32x32 grey image: a bright disc and a dark square on a mid-grey background, light noise."""
    path = tmp_path / "scene.npy"
    np.save(path, disc_and_square_image(32, disc=(10, 11, 4.5), square=(23, 22, 4)))
    return path


def test_detect_end_to_end_writes_the_contract(tmp_path, capsys, monkeypatch):
    import arviz as az

    monkeypatch.setenv(compilation_cache.CACHE_ENV, "off")  # no compilation cache written from the test run
    out = tmp_path / "out"
    assert main(["detect", str(_scene_image(tmp_path)), *FAST, "--seed", "3", "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == OUTPUTS  # no temporary files left behind
    doc = json.loads((out / "detections.json").read_text())
    assert set(doc) == CONTRACT_KEYS
    assert (doc["width"], doc["height"]) == (32, 32)
    assert math.isclose(sum(doc["count_distribution"].values()), 1.0, rel_tol=1e-9)
    mean = sum(int(k) * p for k, p in doc["count_distribution"].items())
    assert doc["count_mean"] == pytest.approx(mean)
    for obj in doc["objects"]:
        assert set(obj) == OBJECT_KEYS
        assert obj["type"] in ("circle", "square")
        assert 0.0 < obj["probability"] <= 1.0
        assert sum(obj["type_probabilities"].values()) == pytest.approx(1.0)
    diag = doc["diagnostics"]
    for key in ("rhat_count", "ess_count", "rhat_log_lik", "ess_log_lik", "acceptance", "warnings"):
        assert key in diag
    assert set(diag["acceptance"]) == {"birth_death_data", "location", "resize"}
    idata = az.from_netcdf(out / "posterior.nc")
    assert idata.posterior["num_objects"].shape == (2, 30)
    # the chains run one after another with their own move schedules
    assert not np.array_equal(idata.sample_stats["move_id"].values[0], idata.sample_stats["move_id"].values[1])
    assert "log_likelihood" in idata.posterior
    text = (out / "diagnostics.txt").read_text()
    assert "R-hat" in text and "ESS" in text and "birth_death_data" in text
    assert ("WARNING" in text) == bool(diag["warnings"])
    assert "objects with probability" in capsys.readouterr().out


def test_warnings_flag_rhat_and_disagreeing_chains():
    ok = {"num_chains": 4, "rhat_count": 1.004, "rhat_log_lik": 1.0, "chain_count_modes": [3, 3, 3, 3],
          "capacity_reached": False, "capacity": 16}
    assert detect.warnings(ok) == []
    bad = dict(ok, rhat_log_lik=1.2, chain_count_modes=[3, 4, 3, 3])
    found = detect.warnings(bad)
    assert any("log likelihood" in w and "1.200" in w for w in found)
    assert any("disagree" in w for w in found)
    assert any("undefined" in w for w in detect.warnings(dict(ok, rhat_count=None)))
    text = detect.diagnostics_text({**bad, "ess_count": 50.0, "ess_log_lik": 40.0, "num_draws": 10,
                                    "num_warmup": 5, "seconds": 1.0, "acceptance": {"location": 0.3},
                                    "warnings": found})
    assert text.count("WARNING:") == len(found) == 2
    assert "restarts of stuck chains: none scheduled" in text
    restarted = detect.diagnostics_text({**bad, "ess_count": 50.0, "ess_log_lik": 40.0, "num_draws": 10,
                                         "num_warmup": 5, "seconds": 1.0, "acceptance": {}, "warnings": [],
                                         "restarts": {"1250": [2, 1, 2, 2]}})
    assert "iteration 1250: 0<-2, 3<-2" in restarted
    assert "none stuck" in detect.restart_text({"1250": [0, 1, 2, 3]})


def _bad_inputs(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    nan = np.full((16, 16), 0.5)
    nan[3, 4] = np.nan
    inf = np.full((16, 16), 0.5)
    inf[0, 0] = np.inf
    arrays = {"nan.npy": nan, "inf.npy": inf, "tiny.npy": np.full((1, 1), 0.5), "four_d.npy": np.zeros((2, 16, 16, 3))}
    for name, array in arrays.items():
        np.save(tmp_path / name, array)
    good = tmp_path / "good.npy"
    np.save(good, np.full((16, 16), 0.5, np.float32))
    negative = tmp_path / "negative.toml"
    negative.write_text('[[types]]\nkind = "circle"\nrate = -1e-3\nradius = [2, 4]\n')
    broken = tmp_path / "broken.toml"
    broken.write_text("[[types]\nkind = circle\n")
    inverted = tmp_path / "inverted.toml"
    inverted.write_text('capacity = 8\n[[types]]\nkind = "circle"\nrate = 1e-3\nradius = [6, 2]\n')
    return {
        "missing file": ([str(tmp_path / "absent.png")], "does not exist"),
        "not an image": ([str(text)], "not an image"),
        "NaN pixels": ([str(tmp_path / "nan.npy")], "NaN"),
        "inf pixels": ([str(tmp_path / "inf.npy")], "inf"),
        "1x1 image": ([str(tmp_path / "tiny.npy")], "1x1"),
        "4-D array": ([str(tmp_path / "four_d.npy")], "4-D"),
        "negative rate": ([str(good), "--prior", str(negative)], "rate"),
        "invalid TOML": ([str(good), "--prior", str(broken)], "TOML"),
        "min > max": ([str(good), "--prior", str(inverted)], "min > max"),
        "missing prior": ([str(good), "--prior", str(tmp_path / "absent.toml")], "absent.toml"),
        "unknown type": ([str(good), "--types", "circle,blob"], "blob"),
        "types and prior": ([str(good), "--types", "circle", "--prior", str(inverted)], "not both"),
        "unknown move": ([str(good), "--moves", "teleport:1"], "teleport"),
        "tempering with slice": ([str(good), "--replicas", "2", "--moves", "slice_location:1"], "slice"),
        "tempering on devices": ([str(good), "--replicas", "2", "--devices", "2"], "one device"),
    }


@pytest.mark.parametrize("case", ["missing file", "not an image", "NaN pixels", "inf pixels", "1x1 image",
                                  "4-D array", "negative rate", "invalid TOML", "min > max", "missing prior",
                                  "unknown type", "types and prior", "unknown move", "tempering with slice",
                                  "tempering on devices"])
def test_bad_input_is_one_line_and_no_output(tmp_path, capsys, case):
    argv, needle = _bad_inputs(tmp_path)[case]
    out = tmp_path / "out"
    code = main(["detect", *argv, "--out", str(out)])
    err = capsys.readouterr().err
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("skyscene detect: error:") and needle in lines[0]
    assert "Traceback" not in err
    assert not out.exists()


def test_out_must_be_a_folder(tmp_path, capsys):
    image = tmp_path / "good.npy"
    np.save(image, np.full((16, 16), 0.5, np.float32))
    taken = tmp_path / "taken"
    taken.write_text("a file")
    assert main(["detect", str(image), "--out", str(taken)]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert taken.read_text() == "a file"


def test_trace_plot_copes_with_a_constant_count(tmp_path):
    import arviz as az

    rng = np.random.default_rng(0)
    idata = az.from_dict(posterior={"num_objects": np.full((2, 20), 4), "log_likelihood": rng.normal(size=(2, 20))})
    detect.plot_trace(idata, tmp_path / "trace.png")
    assert (tmp_path / "trace.png").stat().st_size > 0


def test_trace_plot_copes_with_a_narrow_float32_log_likelihood(tmp_path):
    """A log likelihood near 4e4 in float32 that varies by hundredths: ArviZ's density bins fail on it as
    it is (a 128 x 128 run crashed there), so it is drawn relative to its median."""
    import arviz as az

    rng = np.random.default_rng(0)
    ll = (40000 + 0.01 * rng.normal(size=(4, 200))).astype(np.float32)
    idata = az.from_dict(posterior={"num_objects": rng.integers(5, 7, (4, 200)), "log_likelihood": ll})
    detect.plot_trace(idata, tmp_path / "trace.png")
    assert (tmp_path / "trace.png").stat().st_size > 0


def test_parse_moves():
    assert detect.parse_moves("location:3,resize") == {"location": 3.0, "resize": 1.0}
    for bad in ("location:-1", "location:x", "teleport"):
        with pytest.raises(detect.UserError):
            detect.parse_moves(bad)


def test_compilation_cache_folder(tmp_path):
    assert compilation_cache.compilation_cache_dir({compilation_cache.CACHE_ENV: str(tmp_path)}) == tmp_path
    for off in ("", "0", "off", "OFF"):
        assert compilation_cache.compilation_cache_dir({compilation_cache.CACHE_ENV: off}) is None
    assert compilation_cache.compilation_cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "skyscene" / "jax"


def test_optimization_level_follows_the_sampling_work():
    """Level 0 (fast compilation) for a 128 x 128 image's default run, XLA's default for a photograph the
    size of the coins image (303 x 384, circles) or a longer run, where sampling dominates."""
    from experiments.default_prior import default_prior

    small = default_prior((128, 128))
    assert detect.optimization_level(small, 4, detect.DEFAULT_WARMUP, detect.DEFAULT_DRAWS) == 0
    assert detect.optimization_level(small, 4, 4 * detect.DEFAULT_WARMUP, detect.DEFAULT_DRAWS) is None
    assert detect.optimization_level(default_prior((303, 384), ("circle",)), 4, detect.DEFAULT_WARMUP,
                                     detect.DEFAULT_DRAWS) is None


def test_greedy_start_is_a_better_subset_of_the_candidates():
    """The greedy start (``experiments.greedy_start``) under the end-to-end test's prior (the same compiled
    search): two objects, each one of the fitted candidates, the square where it is, and a log joint above
    the empty scene's and every single candidate's."""
    import jax
    import jax.numpy as jnp

    from experiments.greedy_start import candidate_table, greedy_scene
    from kernels.scene_state import MoveContext, init_state
    from model.scene import scene_from_lists

    # sizes inside the default prior's range for 32 x 32 ([2.5, 4] px)
    image = disc_and_square_image(32, disc=(10, 11, 3.5), square=(22, 21, 3))
    prepared, prior = detect.prepare(image)
    table = candidate_table(prepared, prior)
    scene = greedy_scene(prepared, prior, table)
    active = np.asarray(scene.active)
    assert active.sum() == 2 and np.all(active[:2])
    for i in range(2):
        assert np.any(np.isclose(table["x"], float(scene.x[i])) & np.isclose(table["y"], float(scene.y[i])))
    squares = [(float(scene.x[i]), float(scene.y[i]), float(scene.size[i])) for i in range(2)
               if prior.types[int(scene.kind[i])].name == "square"]
    assert any(np.allclose(sq, (22, 21, 3), atol=0.5) for sq in squares)
    ctx = MoveContext(prior, jnp.asarray(prepared), prepared.shape)
    # one compiled full render for every scene (all have the prior's slot shapes)
    render_joint = jax.jit(lambda sc: (lambda z: (z.log_prior, z.log_likelihood))(init_state(ctx, sc)))
    joint = lambda sc: sum(float(v) for v in render_joint(sc))  # noqa: E731
    best = joint(scene)
    singles = [scene_from_lists(prior.capacity, kind=[int(table["kind"][c])], x=[float(table["x"][c])],
                                y=[float(table["y"][c])], size=[float(table["size"][c])],
                                angle=[float(table["angle"][c])], depth=[0.5]) for c in range(len(table["x"]))]
    assert best > joint(scene_from_lists(prior.capacity, kind=[], x=[], y=[], size=[]))
    assert all(best > joint(single) for single in singles)


def test_greedy_window_gains_match_full_renders():
    """The greedy search's window scores (``model.window.fixed_window_change``) equal the change of
    the full-render log joint, for every candidate added (in front and behind) and every object removed."""
    import jax
    import jax.numpy as jnp

    from experiments.greedy_start import candidate_table, scorer
    from kernels.scene_state import MoveContext, init_state
    from model.scene import scene_from_lists

    image = disc_and_square_image(32, disc=(10, 11, 3.5), square=(22, 21, 3))
    prepared, prior = detect.prepare(image)
    table_np = candidate_table(prepared, prior)
    render, additions, removals, place = scorer(prior, prepared.shape)
    n = len(table_np["x"])
    table = (jnp.asarray(table_np["kind"], jnp.int32),
             *(jnp.asarray(table_np[f], jnp.float32) for f in ("x", "y", "size", "size2", "angle")),
             jnp.ones(n, bool))
    ctx = MoveContext(prior, jnp.asarray(prepared), prepared.shape)
    # the reference: one compiled full render for every scene (op by op it cost ~8 s of the test)
    render_joint = jax.jit(lambda sc: (lambda z: z.log_prior + z.log_likelihood)(init_state(ctx, sc)))
    joint = lambda sc: float(render_joint(sc))  # noqa: E731
    # two overlapping objects: the disc and a square over its edge, so occlusion matters
    scene = scene_from_lists(prior.capacity, kind=[0, 1], x=[10.0, 13.0], y=[11.0, 12.0], size=[3.5, 3.0],
                             depth=[0.3, 0.6])
    state = render(jnp.asarray(prepared), scene)
    base = joint(scene)
    for depth in (0.1, 0.8):
        gains = np.asarray(additions(jnp.asarray(prepared), state, jnp.int32(2), table, jnp.float32(depth)))
        for c in range(n):
            new = place(scene, jnp.int32(2), table, jnp.int32(c), jnp.float32(depth))
            assert gains[c] == pytest.approx(joint(new) - base, abs=0.05), (depth, c)
        assert np.isfinite(gains).sum() >= 2
    losses = np.asarray(removals(jnp.asarray(prepared), state))
    for j in range(2):
        new = scene._replace(active=scene.active.at[j].set(False))
        assert losses[j] == pytest.approx(joint(new) - base, abs=0.05)
    assert np.all(np.isneginf(losses[2:]))


def test_prune_scene_removes_a_copy_and_keeps_the_objects():
    """``greedy_start.prune_scene`` on the disc-and-square image: a shifted copy of the disc behind it and a
    background-coloured disc are removed (each removal raises the log joint), the two objects kept; on the
    image's moments (``model.pixel_moments.image_moments``) the same."""
    from experiments.greedy_start import prune_scene
    from model.pixel_moments import image_moments
    from model.scene import scene_from_lists

    image = disc_and_square_image(32, disc=(10, 11, 3.5), square=(22, 21, 3))
    prepared, prior = detect.prepare(image)
    scene = scene_from_lists(prior.capacity, kind=[0, 1, 0, 0], x=[10.0, 22.0, 10.8, 24.0], y=[11.0, 21.0, 11.4, 8.0],
                             size=[3.5, 3.0, 3.2, 3.0], depth=[0.2, 0.3, 0.6, 0.4])
    for observation in (prepared, image_moments(prepared, prior.centre)):
        pruned, removed = prune_scene(observation, prior, scene)
        assert removed == 2
        np.testing.assert_array_equal(np.asarray(pruned.active)[:4], [True, True, False, False])


def test_precompile_needs_a_given_proposal():
    """``SequentialSampler.precompile`` starts nothing for a kernel that fits its proposal to the concrete
    image in ``init`` (the state shapes cannot be traced), so ``run`` then compiles as usual."""
    from experiments.sequential_sampler import SequentialSampler

    prepared, prior = detect.prepare(disc_and_square_image(32, disc=(10, 11, 3.5), square=(22, 21, 3)))
    sampler = SequentialSampler(detect.build_kernel(0, {"birth_death_fit": 1.0}), prior, chains=2, chunk=10)
    assert sampler.precompile(prepared, warmup=5) is False
    assert sampler._pending is None


def test_occlusion_fits_follow_the_background_model(monkeypatch):
    """The fitted proposal refits under the occlusion scores with one background colour, not with tiles."""
    import dataclasses

    from experiments.default_prior import default_prior
    from kernels.moves import object_proposal

    seen = []
    monkeypatch.setattr(object_proposal, "fit_object_proposal",
                        lambda image, prior, **kw: seen.append(kw["occlusion_fits"]))
    prior = default_prior((64, 64), ("circle",))
    image = np.zeros((64, 64), np.float32)
    detect.fitted_proposal(image, prior)
    detect.fitted_proposal(image, dataclasses.replace(prior, background_tile=16))
    assert seen == [True, False]
