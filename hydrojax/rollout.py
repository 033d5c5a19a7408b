"""The closed loop as a ``lax.scan`` over control periods, run in blocks of
``BLOCK`` periods inside an outer scan (the same numbers; see ``BLOCK`` for why).

Each period k (sampling time L):
  1. the controller reads the sampled joint positions (plus optional encoder noise),
     e_k = q_d(k) − q_meas(k), and sets the valve currents u(k) (TDC / PID, one sample of delay);
  2. the valve stage applies saturation, hysteresis and dead zone → spool command;
  3. the plant advances ``opts.substeps`` integrator steps with the command held (zero-order hold).
A state that leaves the physical range sets the ``diverged`` flag and freezes the state from then
on, so a bad gain set gives a flagged, finite result instead of NaN. The range (``guard``): finite;
|P_L| below ``p_guard`` × the relief valve's cracking pressure (its full-flow override is 10 %, so
a working relief valve never lets P_L get there; without the relief option: × P_s); |v| below
``v_guard`` × the joint's no-load speed (the fastest the valve can drive it); q within the joint
limits widened by ``q_margin``; the measured tracking error below ``e_guard`` (0.2 rad or m: an arm
that far off a millimetre task is lost). Below that guard a bounded oscillation is a limit cycle,
not a divergence: ``hydrojax.analysis.metrics.cycles`` tells them apart (amplitude and frequency per joint,
and a cycle still doubling at the end of the run counts as diverged). Which guard
tripped first, and on which joints, is kept (``GUARDS``, ``Carry.tripped``, ``Trajectory.tripped``,
``describe_trip``), so a flagged run says why.

Float32: a rollout in float32 sums the joint positions in compensated arithmetic (``compensates``,
``Carry.q_lo``; ``RolloutConfig.compensated``), which keeps its tool path within ~2e-3 mm of
float64's over the whole circle (plain float32 sums: 0.01 mm); float64 rollouts are unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from hydrojax import hydraulics, integrators, plant, sensors
from hydrojax.controllers import DEFAULT_ACCEL_FILTER_HZ, KINDS, Gains, Kind, make_controller
from hydrojax.controllers import feedforward as ff_
from hydrojax.controllers.feedforward import FEEDFORWARDS, FeedForward
from hydrojax.types import Model, PlantOptions, PlantState


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static choices of the loop (hashable: changing one recompiles).

    controller: one of ``hydrojax.controllers.KINDS``. L: [s] sampling time. plant: ``PlantOptions``.
    segment: control periods per checkpointed segment (0: one segment, the carry entering every
        period stored for reverse mode: K × a few hundred bytes; see tuning), rounded up to whole
        blocks of ``BLOCK`` (``effective_segment``); K need not be a multiple of it (the last
        segment is padded). Every period is checkpointed either way (``rollout``).
    p_guard: [-] |P_L| beyond p_guard × P_relief (× P_s without relief) counts as divergence.
    v_guard: [-] |v| beyond v_guard × the joint's no-load speed counts as divergence.
    q_margin: [rad or m] beyond the joint limits counts as divergence.
    e_guard: [rad or m] a measured tracking error |q_d − q_meas| beyond it counts as divergence.
    accel_filter_hz: [Hz] acceleration low-pass cut-off of controller 'tdc_accel' (> 0, and
        below the Nyquist frequency 1/(2L) when that controller is chosen).
    compensated: a rollout in a float type narrower than float64 (float32) sums the joint
        positions in compensated arithmetic (``compensates``; False: plain sums, to compare).
        Float64 rollouts never do: their numbers are the same either way.
    feedforward: 'none' (the paper's controller), 'velocity' or 'model': the feed-forward current
        c ⊙ b(k) added to the law's output (``hydrojax.controllers.feedforward``; c = ``Gains.ff``).
    """

    controller: Kind = "tdc"
    L: float = 1e-3
    plant: PlantOptions = PlantOptions()
    segment: int = 0
    p_guard: float = 1.25
    v_guard: float = 3.0
    q_margin: float = 0.5
    e_guard: float = 0.2
    accel_filter_hz: float = DEFAULT_ACCEL_FILTER_HZ
    compensated: bool = True
    feedforward: FeedForward = "none"

    def __post_init__(self):
        if not self.L > 0:
            raise ValueError(f"L (sampling time) must be > 0 s, got {self.L}")
        if self.feedforward not in FEEDFORWARDS:
            raise ValueError(f"feedforward must be one of {', '.join(map(repr, FEEDFORWARDS))}, got {self.feedforward!r}")
        if self.controller not in KINDS:
            raise ValueError(f"controller must be one of {KINDS}, got {self.controller!r}")
        if not self.accel_filter_hz > 0 or (self.controller == "tdc_accel" and not self.accel_filter_hz < 0.5 / self.L):
            raise ValueError(f"accel_filter_hz (cut-off [Hz] of the acceleration filter) must be > 0 and below the "
                             f"Nyquist frequency 1/(2L) = {0.5 / self.L:g} Hz, got {self.accel_filter_hz}")
        if self.segment < 0:
            raise ValueError(f"segment must be >= 0, got {self.segment}")
        nyquist = 0.5 * self.plant.substeps / self.L
        if self.plant.dither_mA > 0 and not self.plant.dither_hz < nyquist:
            raise ValueError(f"plant.dither_hz must be below the substeps' Nyquist frequency substeps/(2L) = "
                             f"{nyquist:g} Hz (raise plant.substeps), got {self.plant.dither_hz}")


# The divergence guards, in the order of the rows of ``guard_flags`` (module doc).
GUARDS = ("non-finite", "pressure", "speed", "joint range", "tracking error")


class Carry(NamedTuple):
    """What flows from one control period to the next."""

    plant: PlantState  # continuous plant state
    ctrl: object  # ControllerState of the control law
    hys: jax.Array  # (P, n) [mA] valve hysteresis memory (``plant.valve_memory``)
    phase: jax.Array  # () [cycles] the driver's dither phase at the period's start, in [0, 1)
    diverged: jax.Array  # () bool, sticky
    tripped: jax.Array  # (len(GUARDS), n) bool: the guards of the first diverged period (else False)
    q_lo: jax.Array | None = None  # (n,) [rad or m] compensation of plant.q (``compensates``), else None


class Trajectory(NamedTuple):
    """Per control period k = 0..K−1 (state after the period, i.e. at t_{k+1}).

    q: (K, n) joint positions; v: (K, n) velocities; P_L: (K, n) [Pa]; u: (K, n) [mA] commanded
    (pre-saturation) current; saturated: (K, n) bool; diverged: () bool (any period diverged);
    diverged_at: () int, first diverged period or K.
    """

    q: jax.Array
    v: jax.Array
    P_L: jax.Array
    u: jax.Array
    saturated: jax.Array
    diverged: jax.Array
    diverged_at: jax.Array
    tripped: jax.Array = None


def guard_bounds(model: Model, cfg: RolloutConfig):
    """(P_max (n,) [Pa], v_max (n,) [rad/s or m/s]): the divergence guard's physical bounds."""
    hyd = model.hyd
    p_ref = hyd.P_relief if cfg.plant.relief else hyd.P_s * jnp.ones_like(hyd.D)
    return cfg.p_guard * p_ref, cfg.v_guard * hydraulics.no_load_speed(hyd)


def guard_flags(model: Model, cfg: RolloutConfig, s: PlantState, *, e) -> jax.Array:
    """(len(GUARDS), n) bool: per guard (rows in ``GUARDS`` order) and joint, whether the state
    ``s`` after a period, with measured tracking error e (n,), is out of the loop's range."""
    finite = jnp.isfinite(s.q) & jnp.isfinite(s.v) & jnp.isfinite(s.P_L) & jnp.isfinite(s.x_v)
    b = model.body
    p_max, v_max = guard_bounds(model, cfg)
    return jnp.stack([
        ~finite,
        jnp.abs(s.P_L) > p_max,
        jnp.abs(s.v) > v_max,
        (s.q < b.q_min - cfg.q_margin) | (s.q > b.q_max + cfg.q_margin),
        jnp.abs(e) > cfg.e_guard,
    ])


def describe_trip(tripped, joint_names=None) -> str | None:
    """'tracking error on j5_wrist_roll' (guards and joints of a (len(GUARDS), n) ``tripped``
    array, host side); None when no guard tripped."""
    import numpy as np

    t = np.asarray(tripped, bool)
    if not t.any():
        return None
    names = joint_names or [f"J{j + 1}" for j in range(t.shape[1])]
    return "; ".join(f"{g} on {', '.join(names[j] for j in np.flatnonzero(t[i]))}"
                     for i, g in enumerate(GUARDS) if t[i].any())


def compensates(cfg: RolloutConfig, dtype) -> bool:
    """Whether a rollout in float ``dtype`` sums the joint positions in compensated arithmetic
    (``integrators.advance_compensated``): with ``cfg.compensated`` and a type narrower than
    float64 (static: decided at trace time)."""
    return cfg.compensated and jnp.finfo(dtype).bits < 64


def initial_carry(model: Model, gains: Gains, q0, *, cfg: RolloutConfig, u_ff0=None) -> Carry:
    """The arm at rest at q0 with holding pressures; controller memory for a clean start: the
    feedback part holds the holding current less the first feed-forward current u_ff0 (n,) [mA]
    (None: no feed-forward), so the applied current starts at the holding current."""
    state, u0 = plant.rest_state(model, q0, cfg.plant)
    init, _ = make_controller(cfg.controller, cfg.accel_filter_hz)
    ctrl = init(gains, cfg.L, jnp.zeros_like(q0), u0 if u_ff0 is None else u0 - u_ff0)
    return Carry(plant=state, ctrl=ctrl, hys=plant.valve_memory(cfg.plant, u0), phase=jnp.zeros((), u0.dtype),
                 diverged=jnp.zeros((), bool),
                 tripped=jnp.zeros((len(GUARDS), q0.shape[-1]), bool),
                 q_lo=jnp.zeros_like(state.q) if compensates(cfg, state.q.dtype) else None)


def control_step(model: Model, gains: Gains, cfg: RolloutConfig, *, plant_state: PlantState, ctrl, q_d, noise,
                 u_ff=None):
    """Measure and control: the encoder reading of ``plant_state.q`` (with ``noise`` (n,)), the
    error e_k = q_d − q_meas, and the control law's u(k) (n,) [mA] with the feed-forward current
    u_ff (n,) [mA] added (None: none). Returns (u, new ctrl memory)."""
    _, update = make_controller(cfg.controller, cfg.accel_filter_hz)
    e = q_d - sensors.measure(model, cfg.plant, plant_state.q, w=noise)
    return update(gains, cfg.L, ctrl, e, model.hyd.u_max, u_ff)


def plant_step(model: Model, cfg: RolloutConfig, plant_state: PlantState, *, hys, u, phase=0.0):
    """Valve and plant over one period with u (n,) [mA] held by the driver: returns (plant state,
    valve memory). With dither (``cfg.plant.dither_mA``) the driver adds it to u at every substep,
    from ``phase`` [cycles] at the period's start, and the valve map runs at every substep."""
    s, _, hys = _plant_step(model, cfg, plant_state, None, hys, u, phase)
    return s, hys


def _plant_step(model: Model, cfg: RolloutConfig, plant_state: PlantState, q_lo, hys, u, phase):
    """``plant_step`` with the positions' compensation q_lo (n,) (``compensates``; None: plain
    sums): returns (plant state, q_lo, valve memory)."""
    opts = cfg.plant
    if opts.dither_mA == 0:
        x_cmd, hys = plant.valve_input(model, opts, u, hys=hys)
        return *integrators.advance_compensated(model, opts, plant_state, q_lo=q_lo, x_cmd=x_cmd, L=cfg.L), hys
    dt = cfg.L / opts.substeps

    def substep(c, i):
        s, lo, h = c
        x_cmd, h = plant.valve_input(model, opts, u + plant.dither(opts, phase + i * dt * opts.dither_hz), hys=h)
        return (*integrators.step_compensated(model, opts, s, lo, x_cmd, dt), h), None

    return jax.lax.scan(substep, (plant_state, q_lo, hys), jnp.arange(opts.substeps, dtype=u.dtype))[0]


def control_period(model: Model, gains: Gains, cfg: RolloutConfig, carry: Carry, q_d, noise, u_ff=None):
    """One period: measure, control (u_ff (n,) [mA]: the period's feed-forward current, or None),
    valve, plant. Returns (carry, per-period outputs)."""
    s = carry.plant
    u, ctrl = control_step(model, gains, cfg, plant_state=s, ctrl=carry.ctrl, q_d=q_d, noise=noise, u_ff=u_ff)
    new, q_lo, hys = _plant_step(model, cfg, s, carry.q_lo, carry.hys, u, carry.phase)
    flags = guard_flags(model, cfg, new, e=ctrl.e1)
    diverged = carry.diverged | jnp.any(flags)
    keep = lambda a, b: jnp.where(diverged, a, b)
    new = jax.tree.map(keep, s, new)
    phase = jnp.mod(carry.phase + cfg.L * cfg.plant.dither_hz, 1.0) if cfg.plant.dither_mA else carry.phase
    carry = Carry(plant=new, ctrl=jax.tree.map(keep, carry.ctrl, ctrl), hys=keep(carry.hys, hys), phase=phase,
                  diverged=diverged,
                  tripped=jnp.where(carry.diverged, carry.tripped, flags),
                  q_lo=None if q_lo is None else keep(carry.q_lo, q_lo))
    return carry, (new.q, new.v, new.P_L, u, saturated(model, u), diverged)


def feedforward_currents(model: Model, gains: Gains, q_d, *, cfg: RolloutConfig, ff=None):
    """(K, n) [mA] the feed-forward current c ⊙ b(k) of each period (``cfg.feedforward``; None for
    'none'): c = ``gains.ff`` (n,), b = ``ff`` (K, n), the basis of
    ``hydrojax.controllers.feedforward.basis``; ff None: that basis computed here from q_d and
    ``model`` (right for the nominal plant; a sampled plant's run passes the nominal basis)."""
    if cfg.feedforward == "none":
        return None
    if getattr(gains, "ff", None) is None:
        raise ValueError(f"feedforward {cfg.feedforward!r} needs gains with feed-forward coefficients (GainsFF)")
    b = ff_.basis(cfg.feedforward, model, q_d, cfg) if ff is None else ff
    return gains.ff * b.astype(q_d.dtype)


def noise_or_default(model: Model, q_d, cfg: RolloutConfig, *, noise, first=0):
    """``noise`` (K, n), else the plant's own encoder noise (seed ``cfg.plant.noise_seed``) of the
    task's periods from ``first`` on when ``cfg.plant.encoder_noise``, else zeros."""
    if noise is not None:
        return noise
    K = q_d.shape[0] - 1
    if cfg.plant.encoder_noise:
        return sensors.noise(jax.random.PRNGKey(cfg.plant.noise_seed), K, model.nl.encoder_noise.astype(q_d.dtype), first)
    return jnp.zeros_like(q_d[1:])


def start_carry(model: Model, gains: Gains, q_d, *, cfg: RolloutConfig, u_ff, start: Carry | None) -> Carry:
    """The carry a rollout starts from: at rest at q_d[0] (``initial_carry``; start None), or the
    closed-loop state ``start`` of a run in progress (``carries_at``: its ctrl.u_prev the applied
    current, turned here into the feedback part less this run's first feed-forward current; its
    divergence flags cleared)."""
    u_ff0 = None if u_ff is None else u_ff[0]
    if start is None:
        return initial_carry(model, gains, q_d[0], cfg=cfg, u_ff0=u_ff0)
    ctrl = start.ctrl if u_ff0 is None else start.ctrl._replace(u_prev=start.ctrl.u_prev - u_ff0)
    return start._replace(ctrl=ctrl, diverged=jnp.zeros((), bool), tripped=jnp.zeros_like(start.tripped))


def carries_at(model: Model, gains: Gains, q_d, cfg: RolloutConfig, starts, noise=None, ff=None) -> Carry:
    """The closed-loop state entering each period of ``starts`` (W,) (host ints, 0 ≤ k < K) of a
    rollout of ``gains`` along q_d (K+1, n) from rest, as a ``Carry`` with a leading (W,) axis:
    where a window of the task that starts on the moving arm starts (``rollout``'s ``start``).
    Its ctrl.u_prev is the current applied in period k−1 (the feedback part plus that period's
    feed-forward), so a window with other feed-forward coefficients starts from the same current.
    A run that diverged before a start gives its frozen last state there. noise, ff: as ``rollout``."""
    import numpy as np

    starts = np.asarray(starts, dtype=int)
    K = q_d.shape[0] - 1
    noise = noise_or_default(model, q_d, cfg, noise=noise)
    u_ff = feedforward_currents(model, gains, q_d, cfg=cfg, ff=ff)
    carry = start_carry(model, gains, q_d, cfg=cfg, u_ff=u_ff, start=None)
    sel = jnp.asarray(starts)
    buf = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(starts), *jnp.shape(x))), carry)
    # the applied current entering period k: the feedback memory plus the feed-forward of k − 1
    prev_ff = None if u_ff is None else jnp.concatenate([u_ff[:1], u_ff[:-1]])
    n_run = int(starts.max()) if starts.size else 0

    def period(c, x):
        carry, buf = c
        k, qd, w = x[:3]
        applied = carry if prev_ff is None else carry._replace(ctrl=carry.ctrl._replace(u_prev=carry.ctrl.u_prev + x[3]))
        hit = sel == k
        buf = jax.tree.map(lambda b, a: jnp.where(hit.reshape((-1,) + (1,) * jnp.ndim(a)), a, b), buf, applied)
        carry, _ = control_period(model, gains, cfg, carry, qd, w, None if u_ff is None else x[4])
        return (carry, buf), None

    ks = jnp.arange(K, dtype=jnp.int32)
    xs = (ks, q_d[:-1], noise) + (() if u_ff is None else (prev_ff, u_ff))
    xs = jax.tree.map(lambda a: a[: n_run + 1], xs)
    (_, buf), _ = jax.lax.scan(period, (carry, buf), xs)
    return buf


def rollout(model: Model, gains: Gains, q_d, cfg: RolloutConfig = RolloutConfig(), noise=None, ff=None,
            start: Carry | None = None, first=0) -> Trajectory:
    """Closed-loop simulation along joint references.

    model: the plant. gains: TDC gains (n,) each (with ``ff`` coefficients when
    ``cfg.feedforward`` is not 'none'). q_d: (K+1, n) joint references at t_k = k L; the arm
    starts at rest at q_d[0], or in the closed-loop state ``start`` (a ``Carry`` of
    ``carries_at``: a window of a task that starts on the moving arm). cfg: static loop choices.
    noise: optional (K, n) encoder noise added to the measured positions; None: the plant's own
    encoder noise (``sensors.noise`` with seed ``cfg.plant.noise_seed``) when
    ``cfg.plant.encoder_noise``, else none; ``first``: the period of the task q_d[0] is at (a
    window's, ``start``), whose noise the window sees (may be traced). ff: optional (K, n)
    feed-forward basis (``feedforward_currents``). Returns a ``Trajectory`` of K periods.
    Pure and jit-able (``rollout_jit`` is the compiled entry point).
    """
    K = q_d.shape[0] - 1
    noise = noise_or_default(model, q_d, cfg, noise=noise, first=first)
    u_ff = feedforward_currents(model, gains, q_d, cfg=cfg, ff=ff)
    carry = (_tangent_everywhere(start_carry(model, gains, q_d, cfg=cfg, u_ff=u_ff, start=start), gains), jnp.zeros((), jnp.int32))

    def period(c, x):
        # stored per period: q, v, P_L, u; the saturation flags follow from u, and the first
        # diverged period is the count of periods before it (``diverged`` is sticky): two
        # stacked outputs fewer in the loop
        c, ok = c
        c, (q, v, P_L, u, _, div) = control_period(model, gains, cfg, c, *x)
        return (c, ok + (~div).astype(jnp.int32)), (q, v, P_L, u)
    S = effective_segment(K, cfg.segment)
    # K is padded up to whole blocks (segments) and the outputs cut back to K: one copy of the
    # period in the compiled program instead of two (a tail loop for the K % BLOCK left over
    # doubled the compile time of a rollout and of its gradient; the padded periods repeat the
    # last reference row, come after every kept output, and so change neither values nor gradients).
    xs = pad_periods((q_d[:-1], noise) + (() if u_ff is None else (u_ff,)), S or BLOCK)
    # every period checkpointed: reverse mode stores the carry entering each period (a few
    # hundred bytes) and recomputes the period's residuals from it in the backward loop. Storing
    # the residuals themselves (hundreds of leaves, each its own stacked buffer and update per
    # period) made value+grad several times slower. No cost without
    # differentiation. prevent_cse=False inside a scan, as jax.checkpoint's docs advise (the scan
    # already keeps XLA from merging the recomputation away).
    step = jax.checkpoint(period, prevent_cse=False)
    if S:
        # nested: one carry stored per segment, each segment's periods recomputed from it
        inner = lambda c, x: blocked_scan(step, c, x)  # noqa: E731 (S is whole blocks)
        end, ys = _in_chunks(jax.checkpoint(inner, prevent_cse=False), carry, xs, S)
    else:
        end, ys = blocked_scan(step, carry, xs)
    q, v, P_L, u = jax.tree.map(lambda y: y[:K], ys)
    end, ok = end
    # a divergence in a padded period (after K) is not one of the task's
    diverged = ok < K
    return Trajectory(q=q, v=v, P_L=P_L, u=u, saturated=saturated(model, u), diverged=diverged,
                      diverged_at=jnp.minimum(ok, K), tripped=end.tripped & diverged)


def saturated(model: Model, u):
    """(..., n) bool: the commanded current u (..., n) [mA] at or beyond the limit u_max."""
    return jnp.abs(u) >= model.hyd.u_max


rollout_jit = jax.jit(rollout, static_argnames=("cfg",))


def _tangent_everywhere(carry: Carry, gains: Gains) -> Carry:
    """``carry`` with 0 · (Σ gains) added to every floating-point leaf: the same values, but each
    leaf now depends on the gains for differentiation. Why: the JVP of ``lax.scan`` finds which
    carry entries have a nonzero tangent by a fixed point, re-tracing the body until the set stops
    growing, and does so again in each of the three nested scans (segments, blocks, periods);
    after one period every entry depends on the gains anyway, so starting from "all" gives the
    same program after one trace per scan (it halves the tracing of the robust objective's
    value+grad)."""
    zero = 0.0 * sum(jnp.sum(g) for g in jax.tree.leaves(gains))
    return jax.tree.map(lambda x: x + zero.astype(x.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, carry)


# The innermost loop runs at most BLOCK periods. XLA:CPU runs a loop body's kernels back to back
# only when every buffer the body touches is <= 512 bytes (its thunk executor's sequential
# threshold); otherwise each kernel goes through dependency tracking, several times the cost of a
# small kernel. One loop over all K periods touches the (K, n) output arrays; blocks of 8 periods
# keep the body's buffers at 8 x 6 float64 = 384 bytes.
BLOCK = 8


def _in_chunks(scan_chunk, carry, xs, size: int):
    """An outer ``lax.scan`` of ``scan_chunk(carry, xs_chunk) -> (carry, ys_chunk)`` over
    consecutive chunks of ``size`` steps of ``xs`` (leading axis K), then one more call of it on
    the K % size steps left. Returns (carry, ys) as one scan would."""
    K = jax.tree.leaves(xs)[0].shape[0]
    nb = K // size
    if nb == 0:
        return scan_chunk(carry, xs)
    full = nb * size
    head = jax.tree.map(lambda x: x[:full].reshape(nb, size, *x.shape[1:]), xs)
    carry, ys = jax.lax.scan(scan_chunk, carry, head)
    ys = jax.tree.map(lambda y: y.reshape(full, *y.shape[2:]), ys)
    if full < K:
        carry, rest = scan_chunk(carry, jax.tree.map(lambda x: x[full:], xs))
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, rest)
    return carry, ys


def blocked_scan(f, carry, xs, *, block: int = BLOCK):
    """``lax.scan(f, carry, xs)`` as a scan over blocks of ``block`` steps: the same values,
    a small innermost loop (see ``BLOCK``). A K that is not a multiple of ``block`` adds a
    second loop for the rest (pad with ``pad_periods`` to keep one)."""
    return _in_chunks(lambda c, x: jax.lax.scan(f, c, x), carry, xs, block)


def pad_periods(xs, multiple: int):
    """xs (pytree, leading axis K) with its last row repeated up to the next multiple of
    ``multiple`` (no copy when K already is one)."""
    K = jax.tree.leaves(xs)[0].shape[0]
    extra = -K % multiple
    if extra == 0:
        return xs
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)]), xs)


def effective_segment(K: int, segment: int) -> int:
    """Periods per checkpointed segment that ``rollout`` uses for K periods: ``segment`` rounded
    up to whole blocks of ``BLOCK`` when 0 < segment < K, else 0 (a single plain scan). Whole
    blocks keep the periods inside a segment in the blocked loop (a segment that is no whole number
    of blocks would run as one unblocked scan, with a much slower value+grad)."""
    return -(-segment // BLOCK) * BLOCK if 0 < segment < K else 0
