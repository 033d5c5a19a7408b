"""``hydrojax bench``: speed of the simulator on the paper's task.

Measured after compilation (compile time reported apart), on the paper's 72 s circle
(73 000 control periods of 1 ms, ramp included) with the built-in arm and default gains:

  forward     one closed-loop rollout (``rollout_jit``): plant-steps/s, real-time factor, kernels
              per loop body, flops per control period (XLA cost analysis, ``period_flops``), HLO
              instructions and thunks executed per period and per innermost loop body with its
              loop-state leaves (``hlo_counts``), leaves of the rollout's ``Carry``;
  grad        value + gradient of ``tuning.losses.tracking_loss`` w.r.t. the gains over the full
              circle, nested checkpointing (``RolloutConfig.segment``): time, ratio to the forward
              rollout and to the forward loss, HLO instructions per period, XLA temporaries
              (compiled memory analysis) and the process's max RSS;
  pinocchio   the loop a user would otherwise write: Python over the periods, ``pin.aba`` plus
              numpy hydraulics (eq. 1 with hydrojax's smoothing, eq. 3, eq. 5, semi-implicit
              Euler, TDC eq. 7 with its one-sample delay and saturation). The first periods of
              the circle are run in at least 5 rounds interleaved with the JAX rollout in the same
              process (both see the same load); the ratio is reported best-vs-best and as the
              median of the per-round ratios; it is checked to agree with the JAX rollout
              (float64: max joint difference < 1e-9 rad);
  montecarlo  ``tuning.montecarlo.evaluate`` (vmapped, sharded over host devices): batches 256
              (first dtype) and 4096 on 2 host devices, 4096 also with
              ``--xla_cpu_experimental_ynn_fusion_type=``, in each dtype (horizons shorten with
              the batch: printed);
  steps       (full mode) accuracy kept by 1 substep of 1 ms semi-implicit Euler against finer
              steps and RK4;
  segments    (full mode) checkpoint segment length (0: every period's carry stored) against
              gradient time, memory and thunks per period.

float32 and float64 both (``--dtype``); a float32 rollout sums the joint positions in compensated
arithmetic (``hydrojax.rollout.compensates``), and the difference of the two is reported as the
max tool-position difference [mm] over the circle (full mode: also that of the plain float32
sums, ``RolloutConfig(compensated=False)``). Monte Carlo batches of 4096 run in either dtype with
XLA's default flags and with ``--xla_cpu_experimental_ynn_fusion_type=`` (what ``hydrojax
montecarlo`` sets): with the default flags XLA:CPU hands the batched 6-vector reductions to its
YNN library, where float32 ran slower than float64. Every part that needs its own JAX set-up (dtype, device
count, XLA flags, a fresh RSS) runs in a subprocess of this module; the reference (IK of the
circle) is solved once and handed over in a .npz. Prints a table, writes DIR/bench.json (at its top
level the headline figures, ``headline``: the interleaved median speed-up against Pinocchio, the
value+grad/forward-loss ratio, the best Monte Carlo plant-steps/s per dtype).

    hydrojax bench [--short] [--out out/bench] [--dtype float32|float64|both]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

SEGMENTS = (0, 3650)  # checkpoint segment lengths of the full mode's gradient children (1000: the float64 single's)
PIN_TOL = 1e-9  # [rad or m] float64 agreement of the Pinocchio loop and the JAX rollout
YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type="


# ------------------------------------------------------------------------------------------------
# set-up shared by the children


# The bench measures the paper's plant (``PlantOptions.ideal()``): the Pinocchio + numpy baseline
# reproduces exactly that plant, so both sides do the same arithmetic. The realistic nominal plant
# adds the spool lag, the relief valve, the directional efficiency and the encoder (a few percent
# of a period's flops).
IDEAL_PLANT = {"spool_lag": False, "relief": False, "directional_eta": False, "quantise": False,
               "encoder_noise": False}


def _overrides(seconds: float | None) -> dict:
    """Config overrides for a circle of ``seconds`` swept time (None: the paper's full circle),
    on the paper's plant (``IDEAL_PLANT``)."""
    if seconds is None:
        return {"plant": dict(IDEAL_PLANT)}
    from hydrojax.task import revolutions_for

    return {"task": {"revolutions": revolutions_for(seconds)}, "plant": dict(IDEAL_PLANT)}


def _load(cache: str, dtype: str):
    """(model, gains, ref, rcfg) from the config and the cached reference, cast to ``dtype``."""
    import numpy as np

    from experiments import build, config
    from hydrojax.task import Reference
    from tuning.montecarlo import cast

    z = np.load(cache, allow_pickle=False)
    cfg = config.load(overrides=json.loads(str(z["overrides"])))
    model = build.make_model(cfg)
    gains = build.make_gains(cfg, model.n, model.hyd)
    rcfg = build.make_rollout_config(cfg)
    ref = Reference(t=z["t"], p_d=z["p_d"], R_d=z["R_d"], q_d=z["q_d"])
    model, gains, ref = cast((model, gains, ref), np.float64 if dtype == "float64" else np.float32)
    return model, gains, ref, rcfg


def _timed(fn, repeat: int):
    """(best, median) wall time [s] of ``repeat`` calls of an already compiled fn()."""
    import jax

    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return min(ts), statistics.median(ts)


def compile_and_time(fn, args: tuple, repeat: int) -> tuple:
    """``jax.jit(fn)`` compiled ahead of time for ``args`` and timed: (compiled, {compile_s,
    best_s, median_s (of ``repeat`` calls), temp_MB, output_MB (XLA's memory analysis)}). The one
    way every benchmark here times a program, compile time apart from run time."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    best, med = _timed(lambda: compiled(*args), repeat)
    return compiled, {"compile_s": compile_s, "best_s": best, "median_s": med,
                      "temp_MB": getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20,
                      "output_MB": getattr(mem, "output_size_in_bytes", float("nan")) / 2**20}


def peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def loop_buffers(compiled) -> list:
    """Largest loop-state buffer [bytes] of every while loop of a compiled program. XLA:CPU runs
    a loop body's kernels back to back only when every buffer it touches is <= 512 bytes
    (hydrojax.rollout.BLOCK); the innermost loop of the rollout should show <= 512."""
    import re

    import numpy as np

    size = {"f64": 8, "s64": 8, "u64": 8, "f32": 4, "s32": 4, "u32": 4, "f16": 2, "bf16": 2, "pred": 1, "s8": 1, "u8": 1}
    out = []
    for line in compiled.as_text().split("\n"):
        m = re.search(r"= \((.*?)\) while\(", line)
        if m:
            shapes = re.findall(r"(\w+)\[([\d,]*)\]", m.group(1))
            nbytes = [size.get(dt, 8) * int(np.prod([int(d) for d in dims.split(",") if d] or [1])) for dt, dims in shapes]
            out.append(max(nbytes, default=0))
    return out


def count_kernels(compiled) -> dict:
    """Fused kernels of a compiled program: in the while body (per control period) and in all."""
    import re

    txt = compiled.as_text()
    comps = re.split(r"\n(?=\S)", txt)
    bodies = set(re.findall(r"while\([^\n]*body=%?([\w.\-]+)", txt))
    per_body = [len(re.findall(r" fusion\(", c)) for c in comps if re.match(r"%?([\w.\-]+)", c)
                and re.match(r"%?([\w.\-]+)", c).group(1) in bodies]
    return {"total": txt.count(" fusion("), "while_bodies": per_body}


# HLO instructions that cost nothing at run time on XLA:CPU (views of buffers, no thunk)
FREE_OPS = frozenset({"parameter", "get-tuple-element", "tuple", "bitcast", "constant", "after-all"})


def _hlo_computations(text: str) -> tuple:
    """(entry name, {computation: [(opcode, called computations, trip count or None, result
    shape)]}) of an HLO module's text (``compiled.as_text()`` or ``as_text(dialect="hlo")``)."""
    import re

    comps, cur, entry = {}, None, None
    for line in text.split("\n"):
        head = re.match(r"(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head and not line.startswith(" "):
            cur = comps.setdefault(head.group(2), [])
            entry = head.group(2) if head.group(1) else entry
            continue
        m = re.match(r"\s+(?:ROOT )?%?[\w.\-]+ = (.+?) ([a-z][\w\-]*)\(", line)
        if cur is None or not m:
            continue
        called = []
        for key in ("condition", "body", "calls", "to_apply"):
            called += re.findall(rf"\b{key}=%?([\w.\-]+)", line)
        for group in re.findall(r"branch_computations=\{([^}]*)\}", line):
            called += [c.strip().lstrip("%") for c in group.split(",")]
        trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
        cur.append((m.group(2), called, int(trip.group(1)) if trip else None, m.group(1)))
    return entry, comps


def hlo_counts(text: str) -> dict:
    """Instruction counts of an HLO module's text: the cost model of a loop on XLA:CPU (a few ns
    per executed instruction, more per top-level kernel).

      instructions  every instruction but the free ones (``FREE_OPS``: parameters, tuple element
                    views, constants), a fusion counted by the instructions fused into it;
      thunks        top-level instructions, each one kernel or copy at run time (a fusion is one);
      executed_instructions, executed_thunks: the same summed over one run from the entry, each
                    loop's body and condition times its trip count (XLA's ``known_trip_count``;
                    1 where unknown);
      loops         per while loop: ``trips``, its body's ``instructions`` and ``thunks`` per
                    iteration, ``tuple_elements`` (leaves of the loop state: the carry, the inputs
                    and outputs it slices, hoisted loop invariants) and ``innermost`` (no loop in
                    its body).
    """
    import re

    entry, comps = _hlo_computations(text)
    memo: dict = {}

    def cost(name: str, top: bool) -> tuple:
        """(instructions, thunks, executed instructions, executed thunks, has a loop) of one
        run of computation ``name`` (``top``: its instructions are thunks, not fused)."""
        if (name, top) not in memo:
            ins = th = ex_i = ex_t = 0
            loop = False
            for op, called, trip, _ in comps.get(name, []):
                if op in FREE_OPS:
                    continue
                if op == "while":
                    loop = True
                    for c in called:
                        ex_i, ex_t = ex_i + (trip or 1) * cost(c, True)[2], ex_t + (trip or 1) * cost(c, True)[3]
                elif op == "fusion":
                    i = cost(called[0], False)[0]
                    ins, th, ex_i, ex_t = ins + i, th + top, ex_i + i, ex_t + top
                elif op in ("call", "conditional") and called:
                    for c in called:  # both branches of a conditional counted: an upper bound
                        ci, ct, cei, cet, cl = cost(c, top)
                        ins, th, ex_i, ex_t, loop = ins + ci, th + ct, ex_i + cei, ex_t + cet, loop or cl
                else:
                    ins, th, ex_i, ex_t = ins + 1, th + top, ex_i + 1, ex_t + top
            memo[(name, top)] = (ins, th, ex_i, ex_t, loop)
        return memo[(name, top)]

    loops = []
    for instrs in comps.values():
        for op, called, trip, shape in instrs:
            if op == "while":
                body = called[1] if len(called) > 1 else called[0]  # condition=, body= in that order
                bi, bt, _, _, inner = cost(body, True)
                loops.append({"trips": trip, "instructions": bi, "thunks": bt, "innermost": not inner,
                              "tuple_elements": len(re.findall(r"\w+\[[\d,]*\]", shape))})
    _, _, ex_i, ex_t, _ = cost(entry, True) if entry else (0, 0, 0, 0, False)
    return {"executed_instructions": ex_i, "executed_thunks": ex_t, "loops": loops}


def loop_summary(compiled, periods: int) -> dict:
    """``hlo_counts`` of a compiled program reduced to the figures per control period:
    instructions and thunks executed per period (the whole run / ``periods``), and per innermost
    loop (the period or its substeps, the holding state's Newton steps) the body's instructions
    and its state's leaves."""
    c = hlo_counts(compiled.as_text())
    inner = [lp for lp in c["loops"] if lp["innermost"]]
    return {"instructions_per_period": c["executed_instructions"] / periods,
            "thunks_per_period": c["executed_thunks"] / periods,
            "body_instructions": [lp["instructions"] for lp in inner],
            "body_tuple_elements": [lp["tuple_elements"] for lp in inner], "loops": c["loops"]}


def period_flops(model, gains, q_d, rcfg) -> dict:
    """XLA cost analysis of one control period compiled alone (``flops_period_program``) and of
    its loop-invariant part, the joint-aligned chain constants (``flops_invariant``), which XLA
    hoists out of the rollout's loop; ``flops_per_period`` = the difference, the work per period."""
    import jax

    from hydrojax.rbda import aligned
    from hydrojax.rollout import control_period, initial_carry

    carry = initial_carry(model, gains, q_d[0], rcfg)
    noise = jax.numpy.zeros_like(q_d[0])

    def flops(f, *a):
        ca = jax.jit(f).lower(*a).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops", float("nan")))

    total = flops(lambda m, g, c, x: control_period(m, g, rcfg, c, x, noise)[0], model, gains, carry, q_d[1])
    inv = flops(aligned.chain, model)
    return {"flops_period_program": total, "flops_invariant": inv, "flops_per_period": total - inv}


# ------------------------------------------------------------------------------------------------
# the Pinocchio + numpy baseline


def pinocchio_loop(model, gains, q_d, rcfg, K: int):
    """The closed loop a user would write without hydrojax: Python over K periods, ``pin.aba``.

    model, gains: hydrojax pytrees (read as float64 numpy); q_d: (≥K+1, n) joint references.
    Same plant (nominal options: nonlinear valve flow, no spool lag / dead zone / hysteresis /
    friction), same start at rest with holding pressures, same TDC law with the one-sample delay
    and the clipped u stored, same semi-implicit Euler with ``rcfg.plant.substeps`` steps.
    Returns (q: (K, n) after each period, seconds of the loop).
    """
    import numpy as np
    import pinocchio as pin

    from hydrojax.reference.pinocchio import pinocchio_model
    from hydrojax.arm import DEFAULT_URDF
    from hydrojax.hydraulics import P_EPS_REL, X_EPS_REL

    opts = rcfg.plant
    if (opts.flow, opts.spool_lag, opts.dead_zone, opts.hysteresis, opts.friction, opts.integrator) != (
            "nonlinear", False, False, False, False, "semi_implicit_euler") or rcfg.controller != "tdc":
        raise ValueError(f"the Pinocchio baseline covers the nominal plant with TDC only, got {rcfg}")
    f = lambda x: np.asarray(x, dtype=np.float64)
    h, b = model.hyd, model.body
    P_s, rho, Cd_w, K_v, u_max = f(h.P_s), f(h.rho), f(h.Cd_w), f(h.K_v), f(h.u_max)
    DN, etaND, B_m, C_tm = f(h.D) * f(h.N), f(h.eta) * f(h.N) * f(h.D), f(h.B_m), f(h.C_tm)
    gain = 4.0 * f(h.beta_e) / f(h.V_t)
    x_eps, p_eps = X_EPS_REL * K_v * u_max, P_EPS_REL * P_s  # the smoothing of hydraulics.valve_flow
    sq_rho = np.sqrt(rho)
    pm, _ = pinocchio_model(DEFAULT_URDF, tool_link="tool", payload_mass=float(b.payload_mass),
                            payload_p=f(b.payload_p), armature=f(h.N) ** 2 * f(h.J_m))
    pm.gravity.linear = f(b.gravity)
    data = pm.createData()
    if pm.nq != pm.nv:
        raise ValueError("the Pinocchio baseline assumes 1-DOF joints with nq == nv")

    K_c0 = np.maximum(f(h.K_c) - C_tm, 0.0)  # the valve's null leakage (hydraulics.null_leakage)
    x_c = np.maximum(2.0 * K_c0 * np.sqrt(rho * P_s) / Cd_w, 1e-12)

    def flow(x_v, P_L):  # eq. 1, smoothed as hydrojax.hydraulics.valve_flow, less the null leakage
        dP = P_s - np.tanh(x_v / x_eps) * P_L
        return Cd_w * x_v * dP / (dP * dP + p_eps * p_eps) ** 0.25 / sq_rho - K_c0 * P_L / (1.0 + (x_v / x_c) ** 2)

    # start at rest at q_d[0], holding pressures (hydraulics.holding_state: closed form + 6 Newton)
    q = f(q_d[0]).copy()
    v = np.zeros_like(q)
    P_L = pin.computeGeneralizedGravity(pm, data, q) / etaND
    leak = C_tm * P_L
    x_v = np.maximum(f(h.K_c), C_tm) * P_L * sq_rho / (Cd_w * np.sqrt(np.maximum(P_s - np.abs(P_L), p_eps)))
    dg_min = 0.1 * Cd_w * np.sqrt(p_eps / rho)
    for _ in range(6):
        th = np.tanh(x_v / x_eps)
        dP = P_s - th * P_L
        s = dP * dP + p_eps * p_eps
        root = dP / s**0.25
        droot = (0.5 * dP * dP + p_eps * p_eps) / s**1.25
        g = 1.0 / (1.0 + (x_v / x_c) ** 2)
        dQ = (Cd_w / sq_rho * (root + x_v * droot * (-P_L * (1.0 - th * th) / x_eps))
              + 2.0 * K_c0 * P_L * x_v * g * g / x_c**2)
        x_v = x_v - (flow(x_v, P_L) - leak) / np.maximum(dQ, dg_min)
    u_prev = x_v / K_v
    e1 = e2 = e3 = np.zeros_like(q)
    m_bar, zeta, w_n = f(gains.m_bar), f(gains.zeta), f(gains.omega_n)
    L = float(rcfg.L)
    c2, c1, c0 = m_bar / L**2, m_bar * 2.0 * zeta * w_n / L, m_bar * w_n**2
    dt, n_sub = L / opts.substeps, opts.substeps
    qd = f(q_d)
    out = np.empty((K, q.size))
    aba = pin.aba
    t0 = time.perf_counter()
    for k in range(K):
        e = qd[k] - q
        u = np.clip(u_prev + c2 * (e1 - 2.0 * e2 + e3) + c1 * (e1 - e2) + c0 * e1, -u_max, u_max)  # eq. 7
        u_prev, e3, e2, e1 = u, e2, e1, e
        x_cmd = K_v * np.clip(u, -u_max, u_max)  # valve stage: saturation
        for _ in range(n_sub):  # semi-implicit Euler
            a = aba(pm, data, q, v, etaND * P_L - B_m * v)
            v = v + dt * a
            P_L = P_L + dt * gain * (flow(x_cmd, P_L) - DN * v - C_tm * P_L)  # eq. 3
            q = q + dt * v
        out[k] = q
    return out, time.perf_counter() - t0


# ------------------------------------------------------------------------------------------------
# children


def child_single(cache: str, dtype: str, repeat: int, segment: int, pin_periods: int, outdir: str,
                 grad: bool = True, flops: bool = True, plain: bool = False) -> dict:
    """Forward rollout, value+grad of the loss, and (float64) the Pinocchio loop, one dtype;
    ``plain`` (float32): also the rollout with plain float32 position sums, its trajectory saved
    for the comparison with float64."""
    import jax
    import numpy as np

    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import rollout_jit

    model, gains, ref, rcfg = _load(cache, dtype)
    K = ref.q_d.shape[0] - 1
    steps = K * rcfg.plant.substeps
    res = {"dtype": dtype, "periods": K, "sim_s": K * rcfg.L, "substeps": rcfg.plant.substeps}

    t0 = time.perf_counter()
    fwd = rollout_jit.lower(model, gains, ref.q_d, rcfg).compile()
    res["forward_compile_s"] = time.perf_counter() - t0
    res["kernels"] = count_kernels(fwd)
    res["hlo"] = loop_summary(fwd, K)
    from hydrojax.rollout import initial_carry

    res["carry_leaves"] = len(jax.tree.leaves(initial_carry(model, gains, ref.q_d[0], rcfg)))
    if flops:
        res.update(period_flops(model, gains, ref.q_d, rcfg))
    res["loop_max_buffer_bytes"] = loop_buffers(fwd)
    traj = fwd(model, gains, ref.q_d)
    if traj.q.dtype != np.dtype(dtype):
        raise AssertionError(f"rollout ran in {traj.q.dtype}, expected {dtype}")
    if bool(traj.diverged):
        raise AssertionError(f"the {dtype} rollout diverged at period {int(traj.diverged_at)}")
    best, med = _timed(lambda: fwd(model, gains, ref.q_d), repeat)
    res.update(forward_s=best, forward_median_s=med, forward_steps_per_s=steps / best, forward_rtf=K * rcfg.L / best,
               forward_us_per_step=best / steps * 1e6)
    p = jax.jit(jax.vmap(lambda q: tool_position(model, q)))(traj.q)
    from experiments.safety import save_npz

    save_npz(Path(outdir) / f"traj_{dtype}.npz", q=np.asarray(traj.q, np.float64), p=np.asarray(p, np.float64))
    if plain:
        import dataclasses

        q = rollout_jit(model, gains, ref.q_d, dataclasses.replace(rcfg, compensated=False)).q
        p = jax.jit(jax.vmap(lambda q: tool_position(model, q)))(q)
        save_npz(Path(outdir) / f"traj_{dtype}_plain.npz", q=np.asarray(q, np.float64), p=np.asarray(p, np.float64))

    if grad:
        res.update(_value_and_grad(model, gains, ref, rcfg, segment, repeat, best))
    if dtype == "float64" and pin_periods:
        Kp = min(pin_periods, K)
        # interleaved rounds (one JAX rollout, then one Pinocchio loop, `rounds` times): both see
        # the same load on a shared machine; the ratio is reported as best-vs-best and as the
        # median of the per-round ratios
        rounds = max(repeat, 5)
        runs, jax_us = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(model, gains, ref.q_d))
            jax_us.append((time.perf_counter() - t0) / steps * 1e6)
            runs.append(pinocchio_loop(model, gains, ref.q_d, rcfg, Kp))
        q_pin, t_pin = runs[0][0], min(t for _, t in runs)
        res["pin_runs_s"] = [t for _, t in runs]
        pin_us = [t / (Kp * rcfg.plant.substeps) * 1e6 for _, t in runs]
        diff = float(np.max(np.abs(q_pin - np.asarray(traj.q[:Kp]))))
        res.update(pin_periods=Kp, pin_s=t_pin, pin_us_per_step=min(pin_us), pin_max_joint_diff=diff,
                   pin_extrapolated_full_s=t_pin / Kp * K, interleaved_rounds=rounds,
                   interleaved_jax_us=jax_us, interleaved_pin_us=pin_us,
                   speedup_interleaved_best=min(pin_us) / min(jax_us),
                   speedup_interleaved_median=statistics.median(p / j for p, j in zip(pin_us, jax_us)))
        res["speedup_vs_pinocchio"] = res["pin_us_per_step"] / res["forward_us_per_step"]
        if not diff < PIN_TOL:
            raise AssertionError(f"Pinocchio loop and JAX rollout differ by {diff:.3e} rad (> {PIN_TOL:g}) over {Kp} periods")
    res["max_rss_MB"] = peak_rss_mb()
    return res


def _value_and_grad(model, gains, ref, rcfg, segment: int, repeat: int, forward_s: float) -> dict:
    """Value + gradient of the tuning loss w.r.t. the gains (nested checkpointing of ``segment``
    periods), against the forward loss and the forward rollout (``forward_s``)."""
    import dataclasses

    import jax
    import numpy as np

    from tuning.losses import LossWeights, tracking_loss

    loss_name = "tuning.losses.tracking_loss"
    lossf = lambda g, c: tracking_loss(model, g, ref, c, LossWeights())[0]  # noqa: E731

    from hydrojax.rollout import effective_segment

    K = ref.q_d.shape[0] - 1
    seg = effective_segment(K, segment)
    gcfg = dataclasses.replace(rcfg, segment=seg)
    res = {"loss": loss_name, "segment": seg}
    _, t = compile_and_time(lambda g: lossf(g, rcfg), (gains,), repeat)
    res["loss_compile_s"], res["loss_s"] = t["compile_s"], t["best_s"]
    vg, t = compile_and_time(jax.value_and_grad(lambda g: lossf(g, gcfg)), (gains,), repeat)
    value, grad = vg(gains)
    gflat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(grad)])
    if not np.all(np.isfinite(gflat)):
        raise AssertionError("non-finite gradient of the loss")
    res.update(grad_compile_s=t["compile_s"], grad_s=t["best_s"], grad_median_s=t["median_s"],
               grad_hlo=loop_summary(vg, K))
    res.update(loss_value=float(value), grad=[float(x) for x in gflat], grad_ratio_forward=res["grad_s"] / forward_s,
               grad_ratio_loss=res["grad_s"] / res["loss_s"], grad_xla_temp_MB=t["temp_MB"])
    return res


def child_grad(cache: str, dtype: str, repeat: int, segment: int) -> dict:
    """Value+grad alone in a fresh process (its max RSS is the gradient's): one segment length."""
    import dataclasses

    import jax

    from tuning.losses import LossWeights, tracking_loss

    model, gains, ref, rcfg = _load(cache, dtype)
    from hydrojax.rollout import effective_segment

    K = ref.q_d.shape[0] - 1
    seg = effective_segment(K, segment)
    gcfg = dataclasses.replace(rcfg, segment=seg)
    vg, t = compile_and_time(jax.value_and_grad(lambda g: tracking_loss(model, g, ref, gcfg, LossWeights())[0]),
                             (gains,), repeat)
    return {"dtype": dtype, "segment": seg, "periods": K, "grad_s": t["best_s"], "grad_median_s": t["median_s"],
            "grad_compile_s": t["compile_s"], "grad_xla_temp_MB": t["temp_MB"], "max_rss_MB": peak_rss_mb(),
            "hlo": loop_summary(vg, K)}


def child_mc(cache: str, dtype: str, repeat: int, batches: list, horizons: list) -> dict:
    """``tuning.montecarlo.evaluate`` throughput per batch on this process's devices."""
    import jax
    import numpy as np

    from tuning import montecarlo as mc
    from tuning import plants

    model, gains, ref, rcfg = _load(cache, dtype)
    spec = plants.parse_spec({})
    nd = len(jax.devices())
    mesh = plants.device_mesh() if nd > 1 else None
    rows = []
    for B, K in zip(batches, horizons):
        K = min(K, ref.q_d.shape[0] - 1)
        _, models, axes, keys = plants.sample(model, spec, jax.random.PRNGKey(0), B, noise_key=jax.random.PRNGKey(1))
        args = (models, axes, gains, ref.q_d[: K + 1], ref.p_d[: K + 1], rcfg, keys)
        t0 = time.perf_counter()
        mc.evaluate(*args, chunk=B, mesh=mesh)
        first = time.perf_counter() - t0
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            r = mc.evaluate(*args, chunk=B, mesh=mesh)
            ts.append(time.perf_counter() - t0)
        best = min(ts)
        steps = B * K * rcfg.plant.substeps
        rows.append({"batch": B, "periods": K, "first_call_s": first, "run_s": best, "steps_per_s": steps / best,
                     "diverged": int(np.sum(r["diverged"]))})
    return {"dtype": dtype, "devices": nd, "xla_flags": os.environ.get("XLA_FLAGS", ""), "rows": rows}


def child_steps(cache: str, seconds: float) -> dict:
    """Accuracy of the integration step: semi-implicit Euler 1, 2, 5, 10 substeps and RK4 against
    RK4 with 10 substeps (0.1 ms), float64, over the first ``seconds`` of the circle."""
    import dataclasses

    import jax
    import numpy as np

    from hydrojax import metrics
    from hydrojax.dynamics import tool_position
    from hydrojax.rollout import rollout_jit

    model, gains, ref, rcfg = _load(cache, "float64")
    K = min(int(round(seconds / rcfg.L)), ref.q_d.shape[0] - 1)
    q_d = ref.q_d[: K + 1]
    sub = ref._replace(t=ref.t[: K + 1], p_d=ref.p_d[: K + 1], q_d=q_d)
    variants = [("semi_implicit_euler", 1), ("semi_implicit_euler", 2), ("semi_implicit_euler", 5),
                ("semi_implicit_euler", 10), ("rk4", 1), ("rk4", 10)]
    trajs, rows = {}, []
    for integ, ns in variants:
        c = dataclasses.replace(rcfg, plant=dataclasses.replace(rcfg.plant, integrator=integ, substeps=ns))
        f = rollout_jit.lower(model, gains, q_d, c).compile()
        tr = f(model, gains, q_d)
        best, _ = _timed(lambda: f(model, gains, q_d), 2)
        trajs[(integ, ns)] = tr
        t1 = metrics.table1(model, tr, sub)
        rows.append({"integrator": integ, "substeps": ns, "dt_ms": rcfg.L / ns * 1e3, "run_s": best,
                     "us_per_period": best / K * 1e6, "diverged": bool(tr.diverged),
                     "rms_mm": t1["errors_mm"]["rms"], "rms_3d_mm": t1["errors_mm"]["rms_3d"]})
    ref_tr = trajs[("rk4", 10)]
    fk = jax.jit(jax.vmap(lambda q: tool_position(model, q)))
    p_ref = np.asarray(fk(ref_tr.q))
    for row, (key, tr) in zip(rows, trajs.items()):
        row["max_joint_diff_rad"] = float(np.max(np.abs(np.asarray(tr.q) - np.asarray(ref_tr.q))))
        row["max_tool_diff_mm"] = float(np.max(np.linalg.norm(np.asarray(fk(tr.q)) - p_ref, axis=1)) * 1e3)
    return {"seconds": K * rcfg.L, "reference": "rk4, 10 substeps (0.1 ms)", "rows": rows}


# ------------------------------------------------------------------------------------------------
# parent


def _spawn(args: list, env_extra: dict | None = None):
    """Start ``python -m experiments.bench <args>`` in a fresh process (its own XLA flags)."""
    from experiments.cli import known_flag

    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env.update(env_extra or {})
    if "XLA_FLAGS" in env:  # less the flags the installed jaxlib does not know (it would abort)
        env["XLA_FLAGS"] = " ".join(f for f in env["XLA_FLAGS"].split() if known_flag(f))
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen([sys.executable, "-m", "experiments.bench", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=root)


def _collect(p, args: list) -> dict:
    stdout, stderr = p.communicate()
    lines = [ln for ln in stdout.splitlines() if ln.startswith("{")]
    if p.returncode != 0 or not lines:
        msg = (stderr.strip().splitlines() or ["?"])[-1]
        raise RuntimeError(f"bench child {args[:2]} failed (rc {p.returncode}): {msg}")
    return json.loads(lines[-1])


def _child(args: list, env_extra: dict | None = None) -> dict:
    return _collect(_spawn(args, env_extra), args)


def _hlo_line(h: dict) -> str:
    return (f"{h['instructions_per_period']:,.0f} instructions and {h['thunks_per_period']:.0f} thunks executed per period; "
            f"innermost loop bodies {h['body_instructions']} instructions, loop-state leaves {h['body_tuple_elements']}")


def _table(res: dict) -> str:
    out = []
    for s in res["single"]:
        d = s["dtype"]
        out.append(f"[{d}] forward rollout, {s['periods']} periods ({s['sim_s']:.0f} s): {s['forward_s'] * 1e3:8.1f} ms "
                   f"(median {s['forward_median_s'] * 1e3:.1f}), {s['forward_steps_per_s']:,.0f} plant-steps/s, "
                   f"{s['forward_us_per_step']:.2f} us/step, real-time x{s['forward_rtf']:.0f}; compile {s['forward_compile_s']:.1f} s; "
                   f"kernels per loop body {s['kernels']['while_bodies']}, largest loop-state buffer "
                   f"{s.get('loop_max_buffer_bytes', '?')} B; " + (
                       f"{s['flops_per_period']:,.0f} flops per period (+{s['flops_invariant']:,.0f} loop-invariant)"
                       if "flops_per_period" in s else "flops per period: full mode only"))
        if "hlo" in s:
            out.append(f"[{d}] forward HLO: {_hlo_line(s['hlo'])}; Carry pytree leaves {s['carry_leaves']}")
        if "grad_s" in s:
            out.append(f"[{d}] value+grad ({s['loss']}, segment {s['segment']}): {s['grad_s']:.3f} s = "
                       f"{s['grad_ratio_forward']:.2f}x forward rollout, {s['grad_ratio_loss']:.2f}x forward loss; "
                       f"XLA temp {s['grad_xla_temp_MB']:.1f} MB; process max RSS {s['max_rss_MB']:.0f} MB; compile {s['grad_compile_s']:.1f} s")
            out.append(f"[{d}] value+grad HLO: {_hlo_line(s['grad_hlo'])}")
        if "pin_us_per_step" in s:
            out.append(f"[{d}] Pinocchio+numpy loop: {s['pin_us_per_step']:.2f} us/step (best of {len(s.get('pin_runs_s', [1]))} "
                       f"runs of {s['pin_periods']} periods, "
                       f"extrapolated {s['pin_extrapolated_full_s']:.1f} s for the circle); agreement max |dq| "
                       f"{s['pin_max_joint_diff']:.2e} rad; JAX forward is {s['speedup_vs_pinocchio']:.1f}x faster")
            out.append(f"[{d}] interleaved, {s['interleaved_rounds']} rounds: JAX {min(s['interleaved_jax_us']):.2f} us/step, "
                       f"Pinocchio {min(s['interleaved_pin_us']):.2f} us/step (best of each): "
                       f"{s['speedup_interleaved_best']:.1f}x best, {s['speedup_interleaved_median']:.1f}x median of the rounds")
    for k, v in res.get("speedup_vs_pinocchio", {}).items():
        out.append(f"speed vs Pinocchio loop [{k}]: {v:.1f}x")
    if res.get("speedup_interleaved_median") is not None:
        out.append(f"headline: forward {res['speedup_interleaved_median']:.2f}x the Pinocchio loop (median of the "
                   f"interleaved rounds)")
    if res.get("value_grad_over_forward_loss") is not None:
        out.append(f"headline: value+grad {res['value_grad_over_forward_loss']:.2f}x the forward loss (same child)")
    for d, v in (res.get("montecarlo_best_steps_per_s") or {}).items():
        if v is not None:
            out.append(f"headline: best Monte Carlo {d}: {v:,.0f} plant-steps/s")
    if "float32_vs_float64_tool_mm" in res:
        out.append(f"float32 (compensated position sums) vs float64: max tool-position difference "
                   f"{res['float32_vs_float64_tool_mm']:.4f} mm, max joint difference {res['float32_vs_float64_joint']:.2e} rad")
    if "float32_plain_vs_float64_tool_mm" in res:
        out.append(f"float32 (plain sums) vs float64: max tool-position difference "
                   f"{res['float32_plain_vs_float64_tool_mm']:.4f} mm, max joint difference "
                   f"{res['float32_plain_vs_float64_joint']:.2e} rad")
    for g in res.get("segments", []):
        if "error" in g:
            out.append(f"[segments] {g['error']}")
            continue
        ratio = f" = {g['grad_ratio_loss']:.2f}x forward loss" if "grad_ratio_loss" in g else ""
        out.append(f"[{g['dtype']}] grad, segment {g['segment']:5d}: {g['grad_s']:.3f} s{ratio}, XLA temp {g['grad_xla_temp_MB']:.1f} MB, "
                   f"{'max RSS of ' + g['rss_of'] if 'rss_of' in g else 'fresh-process max RSS'} {g['max_rss_MB']:.0f} MB, "
                   f"compile {g['grad_compile_s']:.0f} s, "
                   f"{g['hlo']['thunks_per_period']:.0f} thunks per period")
    for m in res.get("montecarlo", []):
        if "error" in m:
            out.append(f"[montecarlo] {m['error']}")
            continue
        flags = m["xla_flags"] or "default flags"
        for r in m["rows"]:
            out.append(f"[{m['dtype']}] Monte Carlo {m['devices']} dev, {flags:45s} batch {r['batch']:5d} x {r['periods']:5d} periods: "
                       f"{r['steps_per_s']:>13,.0f} plant-steps/s (first call {r['first_call_s']:.1f} s)")
    st = res.get("steps")
    if st:
        out.append(f"integration step, first {st['seconds']:.0f} s, against {st['reference']}:")
        for r in st["rows"]:
            out.append(f"   {r['integrator']:20s} x{r['substeps']:2d} (dt {r['dt_ms']:.2f} ms): max |dq| {r['max_joint_diff_rad']:.2e} rad, "
                       f"max tool diff {r['max_tool_diff_mm']:.4f} mm, {r['us_per_period']:.2f} us/period")
    return "\n".join(out)


def headline(res: dict) -> dict:
    """The bench's headline figures, each from one run of this bench (none typed in):
    ``speedup_interleaved_median`` (and ``_best``): the float64 JAX rollout against the Pinocchio
    loop, the median (best) of the per-round ratios of the interleaved rounds in one child;
    ``value_grad_over_forward_loss``: value+grad of the loss over the forward loss, float64, both
    timed in the same child (None where the mode ran no value+grad, e.g. ``--short``);
    ``montecarlo_best_steps_per_s``: {dtype: the best plant-steps/s of any Monte Carlo row of that
    dtype, any devices and flags} (None for a dtype none of whose children ran)."""
    pin = next((s for s in res["single"] if "speedup_interleaved_median" in s), None)
    s64 = next((s for s in res["single"] if s["dtype"] == "float64" and "grad_ratio_loss" in s), None)
    best = {}
    for m in res.get("montecarlo", []):
        if "rows" in m and "dtype" in m:
            rates = [r["steps_per_s"] for r in m["rows"]]
            best[m["dtype"]] = max([best.get(m["dtype"]) or 0.0, *rates])
    dtypes = sorted({s["dtype"] for s in res["single"]} | set(best))
    return {"speedup_interleaved_median": pin["speedup_interleaved_median"] if pin else None,
            "speedup_interleaved_best": pin["speedup_interleaved_best"] if pin else None,
            "value_grad_over_forward_loss": s64["grad_ratio_loss"] if s64 else None,
            "montecarlo_best_steps_per_s": {d: best.get(d) for d in dtypes}}


def main(argv=None) -> int:
    from experiments import safety

    ap = argparse.ArgumentParser(prog="hydrojax bench", description=__doc__.splitlines()[0],
                                 epilog=safety.exit_help(None))
    ap.add_argument("--short", action="store_true", help="quick mode (under a minute on 2 cores, most of it compiling): "
                    "short horizons, one small Monte Carlo batch, no value+grad, no flop count")
    ap.add_argument("--out", default="out/bench", help="output folder (default out/bench)")
    ap.add_argument("--dtype", default="both", choices=("float32", "float64", "both"))
    ap.add_argument("--repeat", type=int, default=None, help="timed repeats per measurement (best reported)")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--arg", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _run_child(args)
    safety.positive_int("--repeat", args.repeat, most=1000)
    from experiments.cli import started

    with started("bench", args, config=False) as (_, out):
        return _run(args, out)


def _run(args, out: Path) -> int:
    from experiments import safety

    t_start = time.perf_counter()
    short = args.short
    repeat = args.repeat or (2 if short else 3)
    dtypes = ["float64", "float32"] if args.dtype == "both" else [args.dtype]

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from experiments import build, config

    seconds = 0.2 if short else None  # short: 0.2 s swept + the ramp (1.2 s, 1200 periods)
    ov = _overrides(seconds)
    run = build.build(config.load(overrides=ov))
    cache = out / "reference.npz"
    safety.save_npz(cache, t=np.asarray(run.ref.t), p_d=np.asarray(run.ref.p_d), R_d=np.asarray(run.ref.R_d),
             q_d=np.asarray(run.ref.q_d), overrides=json.dumps(ov))
    K = run.ref.q_d.shape[0] - 1
    print(f"task: circle r = {run.task.radius * 1e3:g} mm at {run.task.speed:g} deg/s, {K} periods of "
          f"{run.rcfg.L * 1e3:g} ms, plant {run.rcfg.plant}; reference (IK) {run.setup_s:.1f} s; "
          f"{os.cpu_count()} CPUs", flush=True)
    res = {"short": short, "periods": K, "plant": str(run.rcfg.plant), "cpus": os.cpu_count(), "single": []}
    c = str(cache)
    segment = 0 if short else 1000  # short: 1200 periods, plain reverse mode
    pin_periods = 200 if short else 5000
    # Monte Carlo runs (dtype, devices, XLA flags, batches): every program is a compile of ~25 s
    # CPU, most of the child's time, so the full mode keeps a few, all on 2 devices: batches 256
    # and 4096 in the first dtype, 4096 in the other, and 4096 with the YNN flag off in each (the
    # dtypes compared under the same flags: with YNN on, float32 ran slower than float64)
    if short:
        mc_runs = [(dtypes[0], 2, "", [8])]  # one program
    else:
        mc_runs = [(dtypes[0], 2, "", [256, 4096])] + [(d, 2, "", [4096]) for d in dtypes[1:]]
        mc_runs += [(d, 2, YNN_OFF, [4096]) for d in dtypes]
    jobs = []  # (kind, args, extra env)
    for d in dtypes:
        # value+grad in float64 (the dtype of tuning), full mode (its compile alone is > 15 s);
        # flops per period in full mode, one dtype (compiling the period alone: ~14 s CPU)
        kw = {"segment": segment, "pin_periods": pin_periods, "grad": not short and d == "float64",
              "flops": not short and d == dtypes[0],  # the same program in either dtype: counted once
              "plain": not short and d == "float32" and len(dtypes) == 2}  # plain float32 sums, compared
        jobs.append(("single", ["--child", "single", "--cache", c, "--dtype", d, "--out", str(out), "--repeat",
                                str(repeat), "--arg", json.dumps(kw)], {}))
    if not short:
        for S in SEGMENTS:
            jobs.append(("segments", ["--child", "grad", "--cache", c, "--dtype", "float64", "--repeat", "2",
                                      "--arg", json.dumps({"segment": S})], {}))
    for d, nd, fl, batches in mc_runs:
        # horizons shorten with the batch (printed per row); the short mode: 50 periods
        horizons = [50] if short else [max(250, min(5000, 32000 // B)) for B in batches]
        flags = " ".join(x for x in (fl, f"--xla_force_host_platform_device_count={nd}" if nd > 1 else "") if x)
        jobs.append(("montecarlo", ["--child", "mc", "--cache", c, "--dtype", d, "--repeat", str(repeat), "--arg",
                                    json.dumps({"batches": batches, "horizons": horizons})], {"XLA_FLAGS": flags}))
    if not short:
        jobs.append(("steps", ["--child", "steps", "--cache", c, "--arg", json.dumps({"seconds": 10.0})], {}))
    res.update(segments=[], montecarlo=[])
    # short mode: every child at once (timings are then only indicative); full: one after the other,
    # except the integration-step child (accuracy; its times per period are then indicative),
    # which runs beside the others from the start
    procs = [_spawn(a, e) if short or kind == "steps" else None for kind, a, e in jobs]
    for (kind, a, e), p in zip(jobs, procs):
        t_child = time.perf_counter()
        try:
            r = _collect(p, a) if p is not None else _child(a, e)
        except RuntimeError as err:
            if kind == "single":
                raise
            r = {"error": str(err), "args": a, "xla_flags": e.get("XLA_FLAGS", "")}
        # wall time of the child from its start (one started with the others: from the common start)
        r["child_wall_s"] = time.perf_counter() - (t_start if p is not None else t_child)
        if kind == "steps":
            res["steps"] = r
        else:
            res[kind].append(r)
        print(_table({"single": [r] if kind == "single" else [], kind: [r]}) if kind != "steps" else "", flush=True)
    pin = [s for s in res["single"] if "pin_us_per_step" in s]
    if pin:
        res["speedup_vs_pinocchio"] = {s["dtype"]: pin[0]["pin_us_per_step"] / s["forward_us_per_step"] for s in res["single"]}
    if len(dtypes) == 2:
        a, b = (np.load(out / f"traj_{d}.npz") for d in dtypes)
        res["float32_vs_float64_tool_mm"] = float(np.max(np.linalg.norm(a["p"] - b["p"], axis=1)) * 1e3)
        res["float32_vs_float64_joint"] = float(np.max(np.abs(a["q"] - b["q"])))
        if (out / "traj_float32_plain.npz").exists() and not short:
            c = np.load(out / "traj_float32_plain.npz")
            res["float32_plain_vs_float64_tool_mm"] = float(np.max(np.linalg.norm(c["p"] - a["p"], axis=1)) * 1e3)
            res["float32_plain_vs_float64_joint"] = float(np.max(np.abs(c["q"] - a["q"])))
    ok = [r["steps_per_s"] for m in res["montecarlo"] if "rows" in m and m["devices"] == 2 for r in m["rows"]]
    res["montecarlo_best_2dev_steps_per_s"] = max(ok) if ok else None
    s64 = next((s for s in res["single"] if s["dtype"] == "float64" and "grad_s" in s), None)
    loss64 = s64["loss_s"] if s64 else None
    if s64 and not short:  # the single's value+grad is the row of its segment length
        res["segments"].append({"dtype": "float64", "segment": s64["segment"], "periods": s64["periods"],
                                "grad_s": s64["grad_s"], "grad_median_s": s64["grad_median_s"],
                                "grad_compile_s": s64["grad_compile_s"], "grad_xla_temp_MB": s64["grad_xla_temp_MB"],
                                "max_rss_MB": s64["max_rss_MB"], "rss_of": "the float64 single child", "hlo": s64["grad_hlo"]})
        res["segments"].sort(key=lambda g: g.get("segment", -1))
    for g in res["segments"]:
        if "grad_s" in g and loss64:  # the forward loss of the float64 single child, same run
            g["grad_ratio_loss"] = g["grad_s"] / loss64
    res.update(headline(res))
    res["bench_s"] = time.perf_counter() - t_start
    print("\n" + _table(res))
    safety.write_json(out / "bench.json", res, with_provenance=True)
    print(f"\nwrote {out / 'bench.json'} ({res['bench_s']:.0f} s)")
    return 0


def _run_child(args) -> int:
    kw = json.loads(args.arg)
    import jax

    jax.config.update("jax_enable_x64", args.dtype != "float32")
    repeat = args.repeat or 2
    if args.child == "single":
        r = child_single(args.cache, args.dtype, repeat, kw["segment"], kw["pin_periods"], args.out, kw.get("grad", True),
                         kw.get("flops", True), kw.get("plain", False))
    elif args.child == "grad":
        r = child_grad(args.cache, args.dtype, repeat, kw["segment"])
    elif args.child == "mc":
        r = child_mc(args.cache, args.dtype, repeat, kw["batches"], kw["horizons"])
    elif args.child == "steps":
        r = child_steps(args.cache, kw["seconds"])
    else:
        raise ValueError(args.child)
    print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
