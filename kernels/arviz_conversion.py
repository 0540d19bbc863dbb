"""From a ``SceneRJMCMC`` run to an ``arviz.InferenceData``.

Groups:

- ``posterior``: ``num_objects``, per-type ``counts`` (dim ``type``), ``log_likelihood``, ``log_joint``,
  and the compacted slot values ``kind, x, y, size, size2, angle, depth`` (dims ``chain, draw, slot``)
  with inactive slots (``slot >= num_objects``) as NaN, and with an image ``visible``: the pixels each slot's
  object shows in its draw (``kernels.rjmcmc.scene_sites``). Slot labels are arbitrary (the prior is
  exchangeable), so per-slot summaries are not identified; the counts, the densities and the
  occupancy map are.
- ``sample_stats``: ``lp`` (= ``log_joint``), ``move_id``, ``accepted``, ``log_accept_ratio``; the attrs
  ``move_names`` and ``move_acceptance_rate`` (per move, all chains pooled).
- ``occupancy``: the label-invariant occupancy map, ``P(pixel covered by some object | image)``, the
  fraction of draws in which each pixel's centre is inside an active object (``model.render``).
- ``observed_data``: the image, when there is one.

R-hat and ESS come from ArviZ (``az.rhat``, ``az.ess``, ``az.summary``).
"""

from __future__ import annotations

import warnings

import arviz as az
import numpy as np
import xarray as xr

from kernels.occupancy import occupancy_map
from model.scene import SLOT_FIELDS


def to_inference_data(mcmc, occupancy: bool = True) -> az.InferenceData:
    """Convert a finished ``numpyro.infer.MCMC`` run of ``SceneRJMCMC`` to ``arviz.InferenceData``."""
    kernel = mcmc.sampler
    ctx = kernel.context
    prior = ctx.prior
    samples = {k: np.asarray(v) for k, v in mcmc.get_samples(group_by_chain=True).items()}
    extra = {k: np.asarray(v) for k, v in mcmc.get_extra_fields(group_by_chain=True).items()}
    num_chains, num_draws = samples["num_objects"].shape
    capacity = prior.capacity
    active = np.arange(capacity) < samples["num_objects"][..., None]

    type_names = [t.name for t in prior.types]
    coords = {"chain": np.arange(num_chains), "draw": np.arange(num_draws), "slot": np.arange(capacity),
              "type": type_names}
    posterior = {
        "num_objects": (("chain", "draw"), samples["num_objects"]),
        "counts": (("chain", "draw", "type"), samples["counts"]),
        "log_likelihood": (("chain", "draw"), samples["log_likelihood"]),
        "log_joint": (("chain", "draw"), samples["log_joint"]),
    }
    for name in (*SLOT_FIELDS, "visible"):
        if name in samples:
            posterior[name] = (("chain", "draw", "slot"), np.where(active, samples[name].astype(np.float64), np.nan))

    moves = list(kernel.move_names)
    move_id, accepted = extra["move_id"], extra["accepted"].astype(bool)
    rates = [float(accepted[move_id == m].mean()) if np.any(move_id == m) else float("nan")
             for m in range(len(moves))]
    sample_stats = {
        "lp": (("chain", "draw"), samples["log_joint"]),
        "move_id": (("chain", "draw"), move_id.astype(np.int32)),
        "accepted": (("chain", "draw"), accepted),
        "log_accept_ratio": (("chain", "draw"), extra["log_accept_ratio"]),
    }
    at_capacity = float(np.mean(samples["num_objects"] >= capacity))
    attrs = {"inference_library": "skyscene SceneRJMCMC", "capacity": capacity,
             "fraction_at_capacity": at_capacity}
    groups = {
        "posterior": xr.Dataset({k: xr.DataArray(v, dims=d) for k, (d, v) in posterior.items()},
                                coords={k: coords[k] for k in ("chain", "draw", "slot", "type")}, attrs=attrs),
        "sample_stats": xr.Dataset({k: xr.DataArray(v, dims=d) for k, (d, v) in sample_stats.items()},
                                   coords={k: coords[k] for k in ("chain", "draw")},
                                   attrs={"move_names": moves, "move_acceptance_rate": rates}),
    }
    h, w = ctx.shape
    pixel_coords = {"row": np.arange(h), "col": np.arange(w)}
    if occupancy:
        flat = {k: v.reshape((num_chains * num_draws,) + v.shape[2:]) for k, v in samples.items()}
        occ = occupancy_map(prior, flat, ctx.shape)
        groups["occupancy"] = xr.Dataset({"occupancy": xr.DataArray(occ, dims=("row", "col"))}, coords=pixel_coords)
    if ctx.image is not None:
        image = np.asarray(ctx.image)
        dims = ("row", "col") if image.ndim == 2 else ("row", "col", "channel")
        groups["observed_data"] = xr.Dataset({"image": xr.DataArray(image, dims=dims)}, coords=pixel_coords)
    with warnings.catch_warnings():
        # "occupancy" is a skyscene group outside ArviZ's schema; ArviZ keeps it and warns
        warnings.simplefilter("ignore", UserWarning)
        return az.InferenceData(**groups)


def move_acceptance(idata: az.InferenceData) -> dict[str, float]:
    """``{move name: acceptance rate}`` of a converted run."""
    attrs = idata.sample_stats.attrs
    return dict(zip(list(attrs["move_names"]), [float(r) for r in attrs["move_acceptance_rate"]]))
