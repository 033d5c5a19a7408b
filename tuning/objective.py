"""The objective of ``hydrojax tune``: the nominal training loss of a gain set on the task, and
the terms of the robust objective around it (``tuning.robust``, the one robust objective).

Both are functions of the unconstrained gain parameters θ (``tuning.params``, mapped to gains
inside ``bounds``): θ → (loss, aux), returned with a description of the horizon or the terms
(plain data, written to results.json by the command).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from tuning import losses, params, robust


def nominal_loss(model, ref, rcfg, bounds, weights, *, horizon: str = "full", segment: int = 0,
                 windows: int = 8, window_s: float = 4.0, skip_s: float = 0.5, gains0=None):
    """(θ → (loss, aux), description) of the nominal plant on the training horizon.

    model: the nominal ``Model``; ref: the task's ``Reference`` (K+1 samples); rcfg: loop choices
    (``RolloutConfig``; its encoder made exact by ``losses.training_plant``); bounds: the
    ``GainBounds`` of θ; weights: ``losses.LossWeights``. horizon 'full': ``losses.tracking_loss``
    over the whole task, checkpointed every ``segment`` periods; 'windows': ``losses.windowed_loss``
    over ``windows`` windows of ``window_s`` [s] each, the first ``skip_s`` [s] of each left out,
    each starting from the task's closed-loop state at its start under the start gains ``gains0``
    (``losses.start_states``; required for 'windows')."""
    L = rcfg.L
    K = ref.q_d.shape[0] - 1
    rcfg = dataclasses.replace(rcfg, segment=segment, plant=losses.training_plant(rcfg.plant))
    if horizon == "full":
        desc = {"horizon": "full", "periods": K, "segment": rcfg.segment}
        return (lambda th: losses.tracking_loss(model, params.to_gains(th, bounds), ref, cfg=rcfg, weights=weights)), desc
    if gains0 is None:
        raise ValueError("horizon 'windows' needs the start gains (gains0): each window starts on the moving arm")
    length = min(int(round(window_s / L)), K)
    skip = int(round(skip_s / L))
    wref = losses.windows(ref, windows, length)
    starts = jax.jit(losses.start_states, static_argnums=(3, 4, 5))(model, gains0, ref, rcfg, windows, length)
    desc = {"horizon": "windows", "windows": windows, "periods_each": length, "skip": skip,
            "segment": rcfg.segment, "start": "the task's closed-loop state under the start gains"}
    return (lambda th: losses.windowed_loss(model, params.to_gains(th, bounds), wref, cfg=rcfg, weights=weights, skip=skip, starts=starts)), desc


def robust_terms(model, ref, rcfg, *, gains0, bounds, weights, nominal, uncertainty, plant_rcfg,
                 rc: robust.RobustConfig = robust.RobustConfig(), skip_s: float = 0.5, plants_batch=None):
    """(parts, description): the terms of the robust objective of ``rc`` around ``nominal`` (the
    nominal loss, θ → (loss, aux)), as ``robust.robust_parts`` gives them (name → θ → (value,
    aux); ``robust.summed`` makes them one loss).

    gains0: the start ``Gains`` (the integral price's reference); uncertainty: the
    ``tuning.plants.Spec`` the training plants are drawn from; plant_rcfg: the loop choices of
    those plants (the study's nonlinearities on); skip_s [s]: each window's start-up left out;
    plants_batch: (models, axes) trained on instead of draws of ``uncertainty``."""
    rspec = robust.make_spec(model, ref, rcfg, uncertainty=uncertainty, plant_rcfg=plant_rcfg, rc=rc, skip_s=skip_s, gains0=gains0, plants_batch=plants_batch)
    length = rspec.wref.q_d.shape[1] - 1
    parts = robust.robust_parts(nominal, model, lambda th: params.to_gains(th, bounds), weights=weights, spec=rspec)
    priced = [j for j, w in zip(model.body.joint_names, np.broadcast_to(rspec.w_integral, (model.n,))) if w > 0]
    targets = {}
    if "loop_margin" in parts:  # the per-joint targets the hinges hold (the floor 'start' lowers some)
        targets = {"loop_margin_targets": {
            "pm_deg": np.broadcast_to(np.asarray(rspec.pm_target_deg, float), (model.n,)).tolist(),
            "gm_db": np.broadcast_to(np.asarray(rspec.gm_target_db, float), (model.n,)).tolist()}}
    desc = {**vars(rc), **targets, "periods_each": length, "priced_joints": priced,
            "uncertain": list(uncertainty.names), "plant": vars(plant_rcfg.plant)}
    return parts, desc
