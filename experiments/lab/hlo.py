"""What a compiled program costs, read from XLA: compile and run times, peak RSS, the kernels and
buffers of its loops, HLO instructions and thunks per period, and flops per control period
(``hydrojax bench`` and the studies that measure compilation)."""

from __future__ import annotations

import statistics
import time


def timed(fn, repeat: int):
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
    best, med = timed(lambda: compiled(*args), repeat)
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


def period_flops(model, gains, q_d, *, rcfg) -> dict:
    """XLA cost analysis of one control period compiled alone (``flops_period_program``) and of
    its loop-invariant part, the joint-aligned chain constants (``flops_invariant``), which XLA
    hoists out of the rollout's loop; ``flops_per_period`` = the difference, the work per period."""
    import jax

    from hydrojax.rbda import aligned
    from hydrojax.rollout import control_period, initial_carry

    carry = initial_carry(model, gains, q_d[0], cfg=rcfg)
    noise = jax.numpy.zeros_like(q_d[0])

    def flops(f, *a):
        ca = jax.jit(f).lower(*a).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops", float("nan")))

    total = flops(lambda m, g, c, x: control_period(m, g, rcfg, c, x, noise)[0], model, gains, carry, q_d[1])
    inv = flops(aligned.chain, model)
    return {"flops_period_program": total, "flops_invariant": inv, "flops_per_period": total - inv}
