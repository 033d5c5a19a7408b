"""Robust gain tuning: the one robust objective, used by ``hydrojax tune``. Over a fixed batch of
plants sampled from the Monte Carlo uncertainty (``tuning.plants``) it adds to the nominal
tracking loss a risk of the per-plant losses, a stability-margin hinge and a price on the integral
rate of the joints the task holds still (``integral_price``); ``robust_parts`` gives the terms,
``robust_objective`` their sum.

The loss of one plant is ``tuning.losses.windowed_loss``: the mean tracking loss over a few short
windows of the circle, each starting from that plant's closed-loop state at the window's start
under the start gains (``tuning.losses.start_states``: on the moving arm, as the whole run is
there, not at rest while the reference moves on), so one step costs a few thousand
plant-steps per plant, forward and reverse. Over the batch of B plants (``risk_measure``):

    risk = mean_b loss_b                          (risk = "mean")
    risk = mean of the ceil(α B) largest loss_b   (risk = "cvar": CVaR_α, the worst α tail)
    risk = τ·log mean_b exp(loss_b/τ)             (risk = "entropic", the default: a soft maximum)
    risk = max_b loss_b                           (risk = "max")

The gains are the unconstrained θ of ``tuning.params``; ``tuning.solvers.minimise`` steps them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np
from hydrojax.analysis.stability import DEFAULT_POINTS
from tuning import plants
from tuning.losses import start_states, training_plant, windowed_loss
from tuning.losses import windows as windows_of


Risk = Literal["mean", "cvar", "entropic", "max"]
RISKS = get_args(Risk)
Floor = Literal["target", "start"]
FLOORS = get_args(Floor)
TEMPERATURE = 1.0  # [loss units, mm-equivalent] τ of the entropic risk
MARGIN_WIDTH = 1e-5  # [-] softplus width of the stability hinge in spectral radius
# [loss per e-fold] price of a held joint's integral rate Ki/Kp (``integral_price``): ~2.5 % of
# a tuned loss (~4) per e-fold, well above the stopping test's 0.2 % per iteration
INTEGRAL_WEIGHT = 0.1
# [loss per deg or dB] weight of the loop-margin hinges below their targets (``loop_margin_weight``):
# 1 makes 10° short of a target cost about twice a tuned loss. Held to 45° and 6 dB on every joint
# (floor 'target') the default run's loss stalled near 60 from 177, the hinges most of it, at
# 2.5x the nominal RMS Y error; held to the start gains' margins where they are short of the
# targets (floor 'start', the default), the tuned gains kept or raised every joint's phase margin
# and beat the start gains on the held-out plants' median and p95 (docs/usage.md)
LOOP_MARGIN_WEIGHT = 1.0


def _check(cond, name, what, value):
    if not cond:
        raise ValueError(f"{name}: {what}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """The choices of the default robust objective of ``hydrojax tune`` ([tuning.robust]):

    plants, seed: the fixed batch of training plants drawn from the Monte Carlo uncertainty and its
        PRNG seed (the held-out check uses another);
    risk, alpha, temperature: the risk over the batch (``risk_measure``); weight: its weight;
    windows, window_s: training windows of the task per plant, each ``window_s`` seconds;
    margin_factor: the stated gain margin, the loop must stay stable with m̄ × this factor;
    rho_target: the spectral radius it must stay below there; margin_weight [loss per unit of
        spectral radius]: the hinge's weight above the target (close to a hard constraint);
    margin_width: the hinge's softplus width in spectral radius (inactive ~5 widths below target);
    margin_points: operating points of the hinge along the task, the certificate's
        (``hydrojax.analysis.stability.DEFAULT_POINTS``), so that the stated margin holds where it is reported;
    integral_weight [loss per e-fold]: the price of each held joint's integral rate
        (``integral_price``, ``held_joints``), 0 to leave it out;
    pm_target_deg, gm_target_db: the loop margins an engineer signs off, per joint (the loop
        broken at its valve current, the others closed; ``hydrojax.analysis.margins``): phase margin at
        every gain crossover ≥ pm_target_deg [deg], gain margin at every phase crossover ≥
        gm_target_db [dB], at ``loop_margin_points`` operating points of the nominal loop;
        loop_margin_weight [loss per deg or dB]: the hinges' weight below target (0: left out;
        the default 1 makes 10° short of the phase-margin target cost about twice a tuned loss);
        loop_margin_width [deg or dB]: their softplus width; loop_margin_floor: 'target' (each
        joint held to the targets) or 'start' (each joint held to the smaller of the target and
        the start gains' own margin: the tuned gains may not lose margin where the start gains
        are short of the target, and must keep the target where they meet it).
    """

    plants: int = 8
    seed: int = 1
    risk: Risk = "entropic"
    alpha: float = 0.25
    temperature: float = TEMPERATURE
    weight: float = 1.0
    windows: int = 3
    window_s: float = 2.0
    margin_factor: float = 1.5
    rho_target: float = 1.0
    margin_weight: float = 1e5
    margin_width: float = MARGIN_WIDTH
    margin_points: int = DEFAULT_POINTS
    integral_weight: float = INTEGRAL_WEIGHT
    pm_target_deg: float = 45.0
    gm_target_db: float = 6.0
    loop_margin_weight: float = LOOP_MARGIN_WEIGHT
    loop_margin_width: float = 1.0
    loop_margin_points: int = 16
    loop_margin_floor: Floor = "start"

    def __post_init__(self):
        _check(self.risk in RISKS, "risk", f"must be one of {', '.join(map(repr, RISKS))}", self.risk)
        for k in ("plants", "windows", "window_s", "margin_factor", "rho_target", "temperature", "margin_width"):
            _check(getattr(self, k) > 0, k, "must be > 0", getattr(self, k))
        for k in ("weight", "margin_weight", "seed", "integral_weight", "loop_margin_weight"):
            _check(getattr(self, k) >= 0, k, "must be >= 0", getattr(self, k))
        _check(0 <= self.pm_target_deg < 90, "pm_target_deg", "must be in [0, 90) deg", self.pm_target_deg)
        _check(0 <= self.gm_target_db <= 40, "gm_target_db", "must be in [0, 40] dB", self.gm_target_db)
        _check(self.loop_margin_width > 0, "loop_margin_width", "must be > 0", self.loop_margin_width)
        _check(self.loop_margin_points >= 1, "loop_margin_points", "must be >= 1", self.loop_margin_points)
        _check(self.loop_margin_floor in FLOORS, "loop_margin_floor", f"must be one of {', '.join(map(repr, FLOORS))}",
               self.loop_margin_floor)
        _check(0 < self.alpha <= 1, "alpha", "must be in (0, 1]", self.alpha)
        _check(self.margin_points >= 2, "margin_points", "must be >= 2", self.margin_points)


def risk_measure(losses, risk: str = "mean", alpha: float = 0.25, *, temperature: float = TEMPERATURE):
    """() risk of a (B,) vector of per-plant losses:

    mean      their mean;
    cvar      CVaR_α, the mean of the worst ceil(α B): a max-type function, with a kink wherever
              two plants swap places in the tail (a line search then meets a V-shaped valley);
    entropic  τ·log mean_b exp(loss_b/τ), τ = ``temperature`` (the entropic risk measure): smooth,
              between the mean (τ → ∞) and the max (τ → 0), every plant weighted by the softmax
              of its loss;
    max       the worst plant."""
    if risk == "mean":
        return jnp.mean(losses)
    if risk == "cvar":
        k = max(1, math.ceil(alpha * losses.shape[0]))
        return jnp.mean(jax.lax.top_k(losses, k)[0])
    if risk == "entropic":
        return temperature * (jax.nn.logsumexp(losses / temperature) - math.log(losses.shape[0]))
    if risk == "max":
        return jnp.max(losses)
    raise ValueError(f"risk must be one of {RISKS}, got {risk!r}")


class RobustSpec(NamedTuple):
    """What the default robust objective adds to the nominal loss (see ``robust_objective``).

    models, axes: a fixed batch of B sampled plants and its vmap axes (``tuning.plants``);
    wref: the training windows (``tuning.losses.windows``), each plant's loss is their mean;
    starts: each plant's closed-loop state at each window's start (a ``Carry`` of (B, W, ...),
    ``tuning.losses.start_states`` of the start gains on that plant), or None (at rest);
    rcfg: loop choices for the sampled plants (their nonlinearities on); risk, alpha: 'mean' |
    'cvar' | 'max' over the batch; w_risk: weight of that risk term; ops: stability operating
    points of the nominal plant (``hydrojax.analysis.stability.operating_points``) and margin_rcfg its loop
    choices; margin_factor: the
    factor κ on m̄ at which the loop must still be stable (the stated gain margin); rho_target:
    spectral radius it must stay below there; w_margin: [loss per unit ρ] weight of the hinge;
    temperature: τ of the entropic risk; margin_width: width of the hinge's softplus in ρ;
    w_integral: (n,) or one number, the price of each joint's integral rate (``integral_price``)
    against integral_ref (n,), the start gains' integral rates [1/s]."""

    models: object
    axes: object
    wref: object
    rcfg: object
    skip: int
    risk: str
    alpha: float
    w_risk: float
    ops: object
    margin_rcfg: object
    margin_factor: float
    rho_target: float
    w_margin: float
    temperature: float = TEMPERATURE
    margin_width: float = MARGIN_WIDTH
    starts: object = None
    w_integral: float = 0.0
    integral_ref: object = None
    loop_ops: object = None
    f_hz: object = None
    pm_target_deg: object = 45.0
    gm_target_db: object = 6.0
    w_loop_margin: float = 0.0
    loop_margin_width: float = 1.0


def make_spec(model, ref, rcfg, *, uncertainty, plant_rcfg, rc: RobustConfig = RobustConfig(),
              skip_s: float = 0.5, gains0=None, plants_batch=None) -> RobustSpec:
    """The ``RobustSpec`` of the choices ``rc`` on the task ``ref`` (a ``Reference``):
    rc.plants plants drawn from ``uncertainty`` (a ``tuning.plants.Spec``) with
    PRNGKey(rc.seed), simulated with the loop choices ``plant_rcfg`` (the study's
    nonlinearities on) and the exact encoder (``tuning.losses.training_plant``) on rc.windows
    windows of rc.window_s seconds, the first ``skip_s`` seconds of each left out; the margin
    hinge at rc.margin_points operating points of the nominal loop ``rcfg``; the price of integral
    action of the joints the task holds still (``held_joints``) against the start gains ``gains0``
    (required when rc.integral_weight > 0 and a joint is held). plants_batch: (models, axes) to
    train on instead of the draws from ``uncertainty`` (e.g. ``tuning.posterior.draws``)."""
    from hydrojax.analysis import response, smooth_margins, stability

    K = ref.q_d.shape[0] - 1
    loop_on = rc.loop_margin_weight > 0
    loop_ops = stability.operating_points(model, ref.q_d, rcfg, n_points=rc.loop_margin_points) if loop_on else None
    f_hz = jnp.asarray(response.frequency_grid(rcfg.L)) if loop_on else None
    pm_t, gm_t = rc.pm_target_deg, rc.gm_target_db
    if loop_on and rc.loop_margin_floor == "start":
        if gains0 is None:
            raise ValueError("loop_margin_floor = 'start' needs the start gains (make_spec's gains0)")
        pm0, (gm0, _) = jax.jit(lambda g: smooth_margins.phase_and_gain_margins_smooth(model, g, rcfg, ops=loop_ops, f_hz=f_hz))(gains0)
        pm_t, gm_t = (jnp.minimum(t, jnp.where(jnp.isfinite(m), m, t)) for t, m in ((pm_t, pm0), (gm_t, gm0)))
    length = min(int(round(rc.window_s / rcfg.L)), K)
    skip = min(int(round(skip_s / rcfg.L)), length - 1)
    if plants_batch is None:
        plants_batch = (plants.sample_models(model, uncertainty, jax.random.PRNGKey(rc.seed), N=rc.plants),
                        plants.batch_axes(model, uncertainty))
    models, axes = plants_batch
    train_rcfg = dataclasses.replace(plant_rcfg, segment=0, plant=training_plant(plant_rcfg.plant))
    starts = None
    if gains0 is not None:  # each window from the task's closed-loop state on that plant under the start gains
        starts = jax.jit(jax.vmap(lambda m, g, r: start_states(m, g, r, train_rcfg, rc.windows, length),
                                  in_axes=(axes, None, None)))(models, gains0, ref)
    return RobustSpec(
        models=models, axes=axes, wref=windows_of(ref, rc.windows, length), starts=starts,
        rcfg=train_rcfg,
        skip=skip,
        risk=rc.risk, alpha=rc.alpha, w_risk=rc.weight,
        ops=stability.operating_points(model, ref.q_d, rcfg, n_points=rc.margin_points), margin_rcfg=rcfg,
        margin_factor=rc.margin_factor, rho_target=rc.rho_target, w_margin=rc.margin_weight,
        temperature=rc.temperature, margin_width=rc.margin_width,
        w_integral=rc.integral_weight * held_joints(model, ref.q_d, rcfg.L),
        integral_ref=None if gains0 is None else integral_rate(gains0),
        # the loop-margin hinges' points and grid only when they are on (loop_margin_weight > 0)
        loop_ops=loop_ops, f_hz=f_hz, pm_target_deg=pm_t, gm_target_db=gm_t, w_loop_margin=rc.loop_margin_weight,
        loop_margin_width=rc.loop_margin_width)


def margin_penalty(model, gains, rcfg, *, ops, factor, rho_target, weight, width=MARGIN_WIDTH):
    """(penalty, ρ_smax): ``weight`` · softplus((ρ_smax − ρ_target)/width)·width, ρ_smax the smooth
    max spectral radius (``hydrojax.analysis.stability.margin``) of the loop with m̄ × ``factor``."""
    from hydrojax.analysis import stability

    g = gains._replace(m_bar=gains.m_bar * factor)
    rho = 1.0 - stability.margin(model, g, rcfg, ops)
    return weight * width * jax.nn.softplus((rho - rho_target) / width), rho


def loop_margin_penalty(model, gains, rcfg, *, ops, f_hz, pm_target_deg, gm_target_db, weight, width=1.0):
    """(penalty, (pm (n,) [deg], gm (n,) [dB])): ``weight`` · width · Σ_j [softplus((PM*_j − pm_j)/width)
    + softplus((GM*_j − gm_j)/width)], the targets PM* [deg] and GM* [dB] one number or one per
    joint (n,) (a target of 0 leaves that hinge out), pm and gm the smooth per-joint phase and gain margins over
    the operating points ``ops`` (``hydrojax.analysis.smooth_margins.phase_and_gain_margins_smooth``: soft-minima,
    so below the smallest margin along the task).

    A joint whose gain crossover is not found on the grid counts as a phase margin of 0 (the
    target missed): the TDC-PID on a valve is a type-2 loop, |L_j| → ∞ at low frequency, so a
    crossover exists; missing from the grid it lies below ``f_hz[0]``, where the phase is near
    −180°, or above the Nyquist frequency, or the response is not finite. Left as "met", a search
    finds those gains (they track by centimetres). A joint without a phase crossover of positive
    gain margin has no gain margin to lose (it counts as met)."""
    from hydrojax.analysis import smooth_margins

    pm, (gm, _) = smooth_margins.phase_and_gain_margins_smooth(model, gains, rcfg, ops=ops, f_hz=f_hz)
    pm_ok = jnp.where(jnp.isfinite(pm), pm, 0.0)
    gm_ok = jnp.where(jnp.isfinite(gm), gm, gm_target_db + 10 * width)
    pen = jnp.sum(jax.nn.softplus((pm_target_deg - pm_ok) / width) * (jnp.asarray(pm_target_deg) > 0))
    pen = pen + jnp.sum(jax.nn.softplus((gm_target_db - gm_ok) / width) * (jnp.asarray(gm_target_db) > 0))
    return weight * width * pen, (pm, gm)


def held_joints(model, q_d, L: float) -> np.ndarray:
    """(n,) bool: the joints the task holds still, whose reference speed |Δq_d|/L stays below the
    joint's Stribeck velocity (``model.nl.v_s``) over the whole task. Friction, not the tracking of
    a motion, decides how their loop behaves, and a tracking loss hardly sees their gains.
    q_d: (K+1, n) reference; L [s] control period."""
    v = np.abs(np.diff(np.asarray(q_d), axis=0)).max(axis=0) / L
    return v < np.broadcast_to(np.asarray(model.nl.v_s), v.shape)


def integral_rate(gains):
    """(n,) [1/s] the integral rate Ki/Kp = ω_n/(2ζ) of each joint's loop (``hydrojax.controllers.gains.tdc_to_pid``)."""
    return gains.omega_n / (2.0 * gains.zeta)


def integral_price(gains, ref, weight):
    """Σ_j weight_j · log(r_j / ref_j): a constant price per e-fold of each joint's integral rate
    r = ``integral_rate(gains)`` against ref (n,) [1/s]; weight: (n,) or one number [loss per e-fold].
    Zero at ``ref``, negative below it.

    Why (``make_spec`` prices the joints the task holds still, ``held_joints``): a held joint sits
    in static friction, and integral action against it makes stick-slip hunting (Armstrong-Hélouvry
    & Amin, Automatica 1996, for every stabilising PID when static exceeds Coulomb friction). The
    cycle grows over tens of seconds, beyond any training window, and the tracking loss hardly
    depends on such a joint's gains, so without a price its integral action stays where it started.
    With a valve-controlled actuator (a flow source, an integrator of current) the proportional
    term already holds a constant load, so the price buys little tracking error."""
    return jnp.sum(weight * jnp.log(integral_rate(gains) / ref))


def robust_parts(nominal_loss, model, gains_of, *, weights, spec: RobustSpec) -> dict:
    """The terms of the robust objective as separate functions of θ, each θ → (value, aux):
    'nominal' (``nominal_loss`` itself), 'risk' (w_risk · risk over the batch of sampled plants,
    each the mean windowed tracking loss; aux 'plant_losses' (B,), 'plants_diverged') and
    'margin' (the stability-margin hinge; aux 'rho_margin', the smooth max ρ at κ m̄),
    'integral' (``integral_price``) and 'loop_margin' (the phase- and gain-margin hinges,
    ``loop_margin_penalty``; aux 'pm_deg', 'gm_db' per joint); a term of weight 0 is left out. ``summed`` makes them one
    function of θ (``combine`` adds their outputs); ``tuning.grad.value_and_grad_parts`` compiles them
    one after another (one compilation's memory at a time) and runs them side by side (they share
    nothing but θ)."""

    def risk(theta):
        gains = gains_of(theta)
        per, paux = jax.vmap(lambda m, s: windowed_loss(m, gains, spec.wref, cfg=spec.rcfg, weights=weights, skip=spec.skip, starts=s),
                             in_axes=(spec.axes, None if spec.starts is None else 0))(spec.models, spec.starts)
        r = spec.w_risk * risk_measure(per, spec.risk, spec.alpha, temperature=spec.temperature)
        return r, {"plant_losses": per, "plants_diverged": jnp.sum(paux["diverged"])}

    def margin(theta):
        pen, rho = margin_penalty(model, gains_of(theta), spec.margin_rcfg, ops=spec.ops,
                                  factor=spec.margin_factor, rho_target=spec.rho_target, weight=spec.w_margin, width=spec.margin_width)
        return pen, {"rho_margin": rho}

    def integral(theta):
        return integral_price(gains_of(theta), spec.integral_ref, spec.w_integral), {}

    def loop_margin(theta):
        pen, (pm, gm) = loop_margin_penalty(model, gains_of(theta), spec.margin_rcfg, ops=spec.loop_ops, f_hz=spec.f_hz,
                                            pm_target_deg=spec.pm_target_deg, gm_target_db=spec.gm_target_db, weight=spec.w_loop_margin,
                                            width=spec.loop_margin_width)
        return pen, {"pm_deg": pm, "gm_db": gm}

    parts = {"nominal": nominal_loss}
    if spec.w_risk > 0:
        parts["risk"] = risk
    if spec.w_margin > 0:
        parts["margin"] = margin
    if np.any(np.asarray(spec.w_integral) > 0):
        if spec.integral_ref is None:
            raise ValueError("w_integral > 0 needs integral_ref, the start gains' integral rates (make_spec's gains0)")
        parts["integral"] = integral
    if spec.w_loop_margin > 0 and spec.loop_ops is not None:
        parts["loop_margin"] = loop_margin
    return parts


def combine(outs: dict):
    """(loss, aux) of the robust objective from each part's (value, aux) (``robust_parts``): the
    sum, and the nominal aux with every other part's aux added and its value in aux['terms']."""
    loss, aux = outs["nominal"]
    aux = dict(aux)
    terms = dict(aux["terms"])
    for name, (value, part_aux) in outs.items():
        if name != "nominal":
            loss = loss + value
            terms[name] = value
            aux.update(part_aux)
    aux["terms"] = terms
    return loss, aux


def summed(parts: dict):
    """θ → (loss, aux): the parts of ``robust_parts`` evaluated and ``combine``d, as one function."""
    return lambda theta: combine({name: f(theta) for name, f in parts.items()})


def robust_objective(nominal_loss, model, gains_of, *, weights, spec: RobustSpec):
    """θ → (loss, aux): ``nominal_loss(θ)`` (the tracking loss on the nominal plant) plus
    w_risk · risk over the batch of sampled plants (each the mean windowed tracking loss) plus the
    stability-margin hinge plus the price of the held joints' integral rate, as one function
    (``robust_parts`` gives the terms apart). ``gains_of``: θ → Gains. aux: the nominal aux, plus
    'plant_losses' (B,), 'plants_diverged', 'rho_margin' (smooth max ρ at κ m̄) and 'terms' (with
    'risk', 'margin' and 'integral')."""
    return summed(robust_parts(nominal_loss, model, gains_of, weights=weights, spec=spec))
