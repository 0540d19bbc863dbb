"""Random scene states and local edits for the likelihood tests (borders, occlusion, empty, full).

``random_states`` draws batches of scenes that stress the engine: any count from 0 to capacity (both
ends over-represented), centres near the borders, objects hidden behind a larger one in front; and
``random_edit`` makes one local change of a given kind, as the moves do. ``edit_trial`` evaluates one
random edit with the window engine beside a fresh render; ``reference_log_likelihood`` is an
independent float64 NumPy evaluation of the collapsed likelihood from an owner map, and
``assert_deltas_match`` compares the engine's deltas with it.
``disc_and_square_image`` is the small grey test image of the detector's tests.
"""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from scipy.special import gammaln

from typing import NamedTuple

from model import window
from model.appearance import NormalInverseGamma
from model.prior import ScenePrior, type_table
from model.scene import Scene

EDITS = ("add", "remove", "move_near", "move_far", "resize", "rotate", "retype", "depth_swap", "two_slots",
         "to_border")


def _uniform(key, lo, hi):
    return lo + (hi - lo) * jax.random.uniform(key, jnp.shape(lo))


def random_objects(key, prior: ScenePrior, shape, n: int):
    """``n`` objects with prior-valid parameters, a third of the centres within 2 px of a border."""
    tab = {k: jnp.asarray(v) for k, v in type_table(prior).items()}
    h, w = shape
    ks = jax.random.split(key, 9)
    kind = jax.random.randint(ks[0], (n,), 0, prior.num_types)
    x = jax.random.uniform(ks[1], (n,), maxval=w)
    y = jax.random.uniform(ks[2], (n,), maxval=h)
    edge = jax.random.uniform(ks[3], (n,), maxval=2.0)
    side = jax.random.randint(ks[4], (n,), 0, 6)
    x = jnp.where(side == 0, edge, jnp.where(side == 1, w - 1e-3 - edge, x))
    y = jnp.where(side == 2, edge, jnp.where(side == 3, h - 1e-3 - edge, y))
    size = _uniform(ks[5], tab["size_lo"][kind], tab["size_hi"][kind])
    size2 = jnp.where(tab["has_size2"][kind], _uniform(ks[6], tab["size2_lo"][kind], tab["size2_hi"][kind]), size)
    angle = jax.random.uniform(ks[7], (n,)) * tab["angle_period"][kind]
    depth = jax.random.uniform(ks[8], (n,))
    return kind, x, y, size, size2, angle, depth


def random_state(key, prior: ScenePrior, shape) -> Scene:
    """One stress scene (see module docstring); active slots scattered over the capacity."""
    c = prior.capacity
    k_obj, k_count, k_mode, k_perm, k_hide = jax.random.split(key, 5)
    kind, x, y, size, size2, angle, depth = random_objects(k_obj, prior, shape, c)
    mode = jax.random.randint(k_mode, (), 0, 6)
    count = jnp.where(mode == 0, 0, jnp.where(mode == 1, c, jax.random.randint(k_count, (), 1, c + 1)))
    active = jax.random.permutation(k_perm, jnp.arange(c) < count)
    # Hide the objects of slots 1 and 2 behind the biggest-possible object of slot 0, in front.
    tab = {k: jnp.asarray(v) for k, v in type_table(prior).items()}
    hide = jax.random.uniform(k_hide) < 0.5
    big = jnp.asarray(tab["size_hi"])[kind[0]]
    lo = jnp.asarray(tab["size_lo"])[kind[1:3]]
    size = jnp.where(hide, size.at[0].set(big).at[1:3].set(lo), size)
    size2 = jnp.where(hide, size2.at[0].set(jnp.where(tab["has_size2"][kind[0]], jnp.asarray(tab["size2_hi"])[kind[0]], big))
                      .at[1:3].set(jnp.where(tab["has_size2"][kind[1:3]], jnp.asarray(tab["size2_lo"])[kind[1:3]], lo)),
                      size2)
    x = jnp.where(hide, x.at[1:3].set(x[0]), x)
    y = jnp.where(hide, y.at[1:3].set(y[0]), y)
    depth = jnp.where(hide, depth.at[0].set(0.0).at[1:3].set(0.999), depth)
    return Scene(kind.astype(jnp.int32), x, y, size, size2, angle, depth, active)


def random_edit(key, prior: ScenePrior, shape, scene: Scene, edit: int) -> tuple[Scene, jax.Array]:
    """A new scene differing from ``scene`` in at most two slots, and those slots (``EDITS[edit]``)."""
    c = prior.capacity
    k_a, k_b, k_obj, k_step, k_which = jax.random.split(key, 5)
    active = scene.active
    anyslot = jax.random.randint(k_a, (), 0, c)
    logits_on = jnp.where(active, 0.0, -jnp.inf)
    on = jnp.where(jnp.any(active), jax.random.categorical(k_a, logits_on), anyslot)
    off = jnp.where(jnp.all(active), anyslot, jax.random.categorical(k_a, jnp.where(active, -jnp.inf, 0.0)))
    other = jax.random.randint(k_b, (), 0, c)
    kind, x, y, size, size2, angle, depth = random_objects(k_obj, prior, shape, 2)
    tab = {k: jnp.asarray(v) for k, v in type_table(prior).items()}
    step = jax.random.normal(k_step, (4,))

    def put(s, slot, **values):
        return s._replace(**{k: getattr(s, k).at[slot].set(v) for k, v in values.items()})

    def fresh(s, slot, j):
        return put(s, slot, kind=kind[j], x=x[j], y=y[j], size=size[j], size2=size2[j], angle=angle[j],
                   depth=depth[j], active=True)

    k0 = scene.kind[on]
    period = tab["angle_period"][k0]
    branches = [
        lambda: (fresh(scene, off, 0), jnp.stack([off, off])),
        lambda: (put(scene, on, active=False), jnp.stack([on, on])),
        lambda: (put(scene, on, x=jnp.clip(scene.x[on] + 2 * step[0], 0, shape[1] - 1e-3),
                     y=jnp.clip(scene.y[on] + 2 * step[1], 0, shape[0] - 1e-3)), jnp.stack([on, on])),
        lambda: (put(scene, on, x=x[0], y=y[0]), jnp.stack([on, on])),
        lambda: (put(scene, on, size=jnp.clip(scene.size[on] * jnp.exp(0.3 * step[2]), tab["size_lo"][k0], tab["size_hi"][k0]),
                     size2=jnp.where(tab["has_size2"][k0], scene.size2[on] * jnp.exp(0.2 * step[3]),
                                     jnp.clip(scene.size[on] * jnp.exp(0.3 * step[2]), tab["size_lo"][k0], tab["size_hi"][k0]))),
                 jnp.stack([on, on])),
        lambda: (put(scene, on, angle=jnp.mod(scene.angle[on] + step[0], jnp.maximum(period, 1e-3))), jnp.stack([on, on])),
        lambda: (put(scene, on, kind=kind[0], size=size[0], size2=size2[0], angle=angle[0]), jnp.stack([on, on])),
        lambda: (put(put(scene, on, depth=scene.depth[other]), other, depth=scene.depth[on]), jnp.stack([on, other])),
        lambda: (put(fresh(scene, on, 0), other, kind=kind[1], x=x[1], y=y[1], size=size[1], size2=size2[1],
                     angle=angle[1], depth=depth[1], active=jax.random.uniform(k_which) < 0.7), jnp.stack([on, other])),
        lambda: (put(scene, on, x=jnp.where(step[0] > 0, 0.01, shape[1] - 0.01), y=jnp.where(step[1] > 0, 0.01, shape[0] - 0.01)),
                 jnp.stack([on, on])),
    ]
    return jax.lax.switch(edit, branches)


class EditTrial(NamedTuple):
    """One random state ``scene``, its edit ``new`` (changed ``slots``), the engine's ``delta`` and
    ``update`` from the state's ``cache``, and ``fresh``, the cache of a full render of ``new``."""

    scene: Scene
    new: Scene
    slots: jax.Array
    cache: window.LikelihoodCache
    delta: jax.Array
    update: window.CacheUpdate
    fresh: window.LikelihoodCache


def edit_trial(key, edit, prior: ScenePrior, shape, image) -> EditTrial:
    """A random state and a random edit of kind ``edit`` (index into ``EDITS``), evaluated by the window
    engine; jit/vmap-able."""
    k_state, k_edit = jax.random.split(key)
    scene = random_state(k_state, prior, shape)
    new, slots = random_edit(k_edit, prior, shape, scene, edit)
    cache = window.init_cache(prior, scene, image)
    delta, update = window.evaluate_change(prior, image, scene, new, cache, slots)
    return EditTrial(scene, new, slots, cache, delta, update, window.init_cache(prior, new, image))


def reference_deltas(prior: ScenePrior, owner_old, owner_new, image) -> tuple[np.ndarray, np.ndarray]:
    """Float64 ``log p(image | owner_new) - log p(image | owner_old)`` per case, and the first term."""
    img = np.asarray(image)
    new_ll = np.array([reference_log_likelihood(prior, o, img) for o in owner_new])
    return new_ll - np.array([reference_log_likelihood(prior, o, img) for o in owner_old]), new_ll


def assert_deltas_match(delta, ref, log_lik, labels) -> None:
    """Every engine ``delta`` equals the float64 reference ``ref`` (``reference_deltas``).

    The window delta is formed from the changed pixels' statistics (no large sums cancel); what is left
    is float32 rounding of each component's cached scatter, ~1e-7 of its sums (hence the ``|log_lik|``
    term). ``labels[i]`` names case ``i`` in the failure message."""
    delta = np.asarray(delta)
    err = np.abs(delta - ref)
    tol = 2e-3 + 1e-5 * np.abs(ref) + 5e-6 * np.abs(log_lik)
    worst = int(np.argmax(err - tol))
    assert np.all(err <= tol), (labels[worst], float(delta[worst]), ref[worst])


def reference_log_likelihood(prior: ScenePrior, owner: np.ndarray, image: np.ndarray) -> float:
    """Float64 log p(image | owner map): NIG marginal per component (known Gaussian background), under the
    prior's likelihood power ``beta`` (every pixel counts ``beta`` times: statistics scaled by ``beta``).
    With ``prior.background_tile = s > 0`` the background pixels of each ``s x s`` tile (pixel ``(r, c)`` in
    tile ``(r // s, c // s)``) are a component of their own."""
    y = np.asarray(image, np.float64)
    y = y[..., None] if y.ndim == 2 else y
    owner = np.asarray(owner)
    cap = prior.capacity
    s = prior.background_tile
    if s > 0:
        rows, cols = np.indices(owner.shape)
        tile = (rows // s) * (-(-owner.shape[1] // s)) + cols // s
        owner = np.where(owner == cap, cap + tile, owner)
    owner = owner.reshape(-1)
    z = y.reshape(-1, y.shape[-1])
    comps = max(cap + 1, int(owner.max()) + 1)
    power = prior.likelihood_power
    n = power * np.bincount(owner, minlength=comps).astype(np.float64)
    total = 0.0
    for ch in range(z.shape[1]):
        s1 = power * np.bincount(owner, weights=z[:, ch], minlength=comps)
        s2 = power * np.bincount(owner, weights=z[:, ch] ** 2, minlength=comps)
        total += float(np.sum(_nig64(n[:cap], s1[:cap], s2[:cap], prior.appearance)))
        bg = prior.background
        if isinstance(bg, NormalInverseGamma):
            total += float(np.sum(_nig64(n[cap:], s1[cap:], s2[cap:], bg)))
        else:
            sq = np.sum(s2[cap:] - 2 * bg.mean * s1[cap:] + n[cap:] * bg.mean ** 2)
            total += -0.5 * np.sum(n[cap:]) * np.log(2 * np.pi * bg.sd ** 2) - 0.5 * sq / bg.sd ** 2
    return total


def _nig64(n, s1, s2, p: NormalInverseGamma):
    """NIG log marginal from raw sums ``s1 = sum y``, ``s2 = sum y^2`` (float64, textbook form)."""
    t1 = s1 - n * p.mean
    t2 = s2 - 2 * p.mean * s1 + n * p.mean ** 2
    kn = p.kappa + n
    an = p.alpha + n / 2
    bn = p.beta + 0.5 * (t2 - t1 ** 2 / kn)
    return (gammaln(an) - gammaln(p.alpha) + p.alpha * np.log(p.beta) - an * np.log(bn)
            + 0.5 * (np.log(p.kappa) - np.log(kn)) - 0.5 * n * np.log(2 * np.pi))


def disc_and_square_image(side: int, disc: tuple[float, float, float], square: tuple[float, float, float],
                          seed: int = 0) -> np.ndarray:
    """A ``side x side`` float32 grey image: a bright disc ``(cx, cy, radius)`` (0.9) and a dark axis-aligned
    square ``(cx, cy, half_side)`` (0.1) on a 0.45 background, noise sd 0.02, clipped to [0, 1]."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[:side, :side] + 0.5
    image = np.full((side, side), 0.45)
    image[(cols - disc[0]) ** 2 + (rows - disc[1]) ** 2 <= disc[2] ** 2] = 0.9
    image[(np.abs(cols - square[0]) <= square[2]) & (np.abs(rows - square[1]) <= square[2])] = 0.1
    return np.clip(image + 0.02 * rng.standard_normal(image.shape), 0, 1).astype(np.float32)
