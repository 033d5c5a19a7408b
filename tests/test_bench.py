"""``hydrojax bench``: the short mode runs, and the baseline it times agrees with the rollout.

No wall-clock assertions: timings depend on the machine; only results and the report's shape.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.commands import bench
from experiments.lab import bench_children, hlo
from experiments.runtime import build, config
from hydrojax.reference import numpy_plant
from hydrojax.rollout import rollout_jit


@pytest.fixture(scope="module")
def short_run():
    return build.build(config.load(overrides=bench_children.overrides(0.2)))


@pytest.mark.slow
def test_pinocchio_loop_matches_rollout(short_run):
    """The Python loop of pin.aba + numpy hydraulics is the same closed loop as the JAX rollout."""
    r = short_run
    K = 300
    traj = rollout_jit(r.model, r.gains, r.ref.q_d[: K + 1], r.rcfg)
    q_pin, _ = numpy_plant.pinocchio_loop(r.model, r.gains, r.ref.q_d, rcfg=r.rcfg, K=K)
    diff = np.max(np.abs(q_pin - np.asarray(traj.q)))
    assert diff < bench_children.PIN_TOL, f"max joint difference Pinocchio loop vs rollout: {diff:.3e} rad"
    assert np.max(np.abs(q_pin[-1] - q_pin[0])) > 1e-6, "the arm should move over the horizon"


@pytest.mark.slow
def test_pinocchio_loop_with_substeps(short_run):
    import dataclasses

    r = short_run
    K = 100
    rcfg = dataclasses.replace(r.rcfg, plant=dataclasses.replace(r.rcfg.plant, substeps=3))
    traj = rollout_jit(r.model, r.gains, r.ref.q_d[: K + 1], rcfg)
    q_pin, _ = numpy_plant.pinocchio_loop(r.model, r.gains, r.ref.q_d, rcfg=rcfg, K=K)
    assert np.max(np.abs(q_pin - np.asarray(traj.q))) < bench_children.PIN_TOL


@pytest.mark.slow
def test_kernel_count_reports_the_loop_body(short_run):
    r = short_run
    # the shapes of test_pinocchio_loop_matches_rollout (K = 300): the compile cache has the program
    c = rollout_jit.lower(r.model, r.gains, r.ref.q_d[:301], r.rcfg).compile()
    k = hlo.count_kernels(c)
    assert len(k["while_bodies"]) >= 1 and all(n > 0 for n in k["while_bodies"]) and k["total"] >= max(k["while_bodies"])


@pytest.mark.slow
def test_short_mode_runs(tmp_path):
    assert bench.main(["--short", "--out", str(tmp_path)]) == 0
    res = json.loads((tmp_path / "bench.json").read_text())
    s64 = next(s for s in res["single"] if s["dtype"] == "float64")
    assert s64["pin_max_joint_diff"] < bench_children.PIN_TOL
    assert {s["dtype"] for s in res["single"]} == {"float32", "float64"}
    assert res["float32_vs_float64_tool_mm"] >= 0.0
    for m in res["montecarlo"]:
        assert "rows" in m, m.get("error")
        assert all(r["steps_per_s"] > 0 and r["diverged"] == 0 for r in m["rows"])
    # the headline figures at top level, from this run's own children
    assert res["speedup_interleaved_median"] == s64["speedup_interleaved_median"] > 0
    assert res["value_grad_over_forward_loss"] is None  # the short mode times no value+grad
    best = res["montecarlo_best_steps_per_s"]
    assert set(best) == {"float32", "float64"}
    assert best["float64"] == max(r["steps_per_s"] for m in res["montecarlo"] if m["dtype"] == "float64" for r in m["rows"])


def test_headline_figures_come_from_the_run():
    """``bench.headline``: the interleaved median ratio and the value+grad ratio of the float64
    child, the best Monte Carlo rate per dtype over every child of that dtype."""
    res = {"single": [{"dtype": "float32"},
                      {"dtype": "float64", "speedup_interleaved_median": 7.1, "speedup_interleaved_best": 7.4,
                       "grad_ratio_loss": 4.9}],
           "montecarlo": [{"dtype": "float64", "rows": [{"steps_per_s": 2.0e5}, {"steps_per_s": 5.8e5}]},
                          {"dtype": "float64", "rows": [{"steps_per_s": 3.0e5}]},
                          {"dtype": "float32", "rows": [{"steps_per_s": 8.2e5}]},
                          {"error": "child failed", "xla_flags": ""}]}
    h = bench.headline(res)
    assert h == {"speedup_interleaved_median": 7.1, "speedup_interleaved_best": 7.4,
                 "value_grad_over_forward_loss": 4.9,
                 "montecarlo_best_steps_per_s": {"float32": 8.2e5, "float64": 5.8e5}}
    h = bench.headline({"single": [{"dtype": "float64"}], "montecarlo": []})
    assert h["speedup_interleaved_median"] is None and h["montecarlo_best_steps_per_s"] == {"float64": None}


# The compiled HLO of the tiny scan below (XLA:CPU, jax 0.10), cut to what the counter reads: the
# loop body runs a copy and three fusions (the counter's add, a*2+b, sin b): 4 thunks, 6
# instructions (copy, add, broadcast, multiply, add, sine); 5 trips, 3 loop-state leaves.
TINY_HLO = """HloModule jit_f, is_scheduled=true

%fused_computation (param_0.1: f64[3], param_1.1: f64[3]) -> f64[3] {
  %param_1.1 = f64[3]{0} parameter(1)
  %constant.1 = f64[] constant(2)
  %broadcast.2 = f64[3]{0} broadcast(%constant.1), dimensions={}
  %mul.2 = f64[3]{0} multiply(%param_1.1, %broadcast.2)
  %param_0.1 = f64[3]{0} parameter(0)
  ROOT %add.2 = f64[3]{0} add(%mul.2, %param_0.1)
}

%wrapped_add_computation (param_0.2: s64[], param_1.2: s64[]) -> s64[] {
  %param_0.2 = s64[] parameter(0)
  %param_1.2 = s64[] parameter(1)
  ROOT %add.4 = s64[] add(%param_0.2, %param_1.2)
}

%wrapped_sine_computation (param_0.3: f64[3]) -> f64[3] {
  %param_0.3 = f64[3]{0} parameter(0)
  ROOT %sin.2 = f64[3]{0} sine(%param_0.3)
}

%region_0.2 (arg_tuple.1: (s64[], f64[3], f64[3])) -> (s64[], f64[3], f64[3]) {
  %arg_tuple.1 = (s64[], f64[3]{0}, f64[3]{0}) parameter(0)
  %constant.4 = s64[] constant(1)
  %get-tuple-element.8 = f64[3]{0} get-tuple-element(%arg_tuple.1), index=2
  %get-tuple-element.7 = f64[3]{0} get-tuple-element(%arg_tuple.1), index=1
  %get-tuple-element.6 = s64[] get-tuple-element(%arg_tuple.1), index=0
  %copy.5 = f64[3]{0} copy(%get-tuple-element.8)
  %wrapped_add = s64[] fusion(%get-tuple-element.6, %constant.4), kind=kLoop, calls=%wrapped_add_computation
  %multiply_add_fusion = f64[3]{0} fusion(%copy.5, %get-tuple-element.7), kind=kLoop, calls=%fused_computation
  %wrapped_sine = f64[3]{0} fusion(%copy.5), kind=kLoop, calls=%wrapped_sine_computation
  ROOT %tuple.6 = (s64[], f64[3]{0}, f64[3]{0}) tuple(%wrapped_add, %multiply_add_fusion, %wrapped_sine)
}

%wrapped_compare_computation (param_0.4: s64[], param_1.3: s64[]) -> pred[] {
  %param_0.4 = s64[] parameter(0)
  %param_1.3 = s64[] parameter(1)
  ROOT %lt.0 = pred[] compare(%param_0.4, %param_1.3), direction=LT
}

%region_1.3 (arg_tuple.3: (s64[], f64[3], f64[3])) -> pred[] {
  %arg_tuple.3 = (s64[], f64[3]{0}, f64[3]{0}) parameter(0)
  %constant.6 = s64[] constant(5)
  %get-tuple-element.9 = s64[] get-tuple-element(%arg_tuple.3), index=0
  ROOT %wrapped_compare = pred[] fusion(%get-tuple-element.9, %constant.6), kind=kLoop, calls=%wrapped_compare_computation
}

%while.6_computation (tuple.7: (s64[], f64[3], f64[3])) -> (s64[], f64[3], f64[3]) {
  %tuple.7 = (s64[], f64[3]{0}, f64[3]{0}) parameter(0)
  ROOT %while.0 = (s64[], f64[3]{0}, f64[3]{0}) while(%tuple.7), condition=%region_1.3, body=%region_0.2, backend_config={"known_trip_count":{"n":"5"}}
}

ENTRY %main.4 (x.1: f64[3], y.1: f64[3]) -> (f64[3], f64[3]) {
  %x.1 = f64[3]{0} parameter(0)
  %y.1 = f64[3]{0} parameter(1)
  %constant.7 = s64[] constant(0)
  %copy.9 = f64[3]{0} copy(%x.1)
  %copy.10 = f64[3]{0} copy(%y.1)
  %copy.11 = s64[] copy(%constant.7)
  %tuple.2 = (s64[], f64[3]{0}, f64[3]{0}) tuple(%copy.11, %copy.9, %copy.10)
  %call = (s64[], f64[3]{0}, f64[3]{0}) call(%tuple.2), to_apply=%while.6_computation
  %while.9 = f64[3]{0} get-tuple-element(%call), index=2
  %while.8 = f64[3]{0} get-tuple-element(%call), index=1
  ROOT %tuple.5 = (f64[3]{0}, f64[3]{0}) tuple(%while.8, %while.9)
}
"""


def test_hlo_counts_a_known_module():
    """Counted by hand from TINY_HLO: body 6 instructions in 4 thunks, condition 1 in 1; the
    entry's 3 copies once, the body and the condition 5 times each."""
    c = hlo.hlo_counts(TINY_HLO)
    assert c["loops"] == [{"trips": 5, "instructions": 6, "thunks": 4, "innermost": True, "tuple_elements": 3}]
    assert c["executed_instructions"] == 3 + 5 * (6 + 1)
    assert c["executed_thunks"] == 3 + 5 * (4 + 1)


def test_hlo_counts_grow_with_the_loop_body():
    """Compiled for real: each extra sine in a scan's body is one more instruction per iteration
    (a sine is neither fused away nor folded), and nesting the scan multiplies by the trips."""
    import jax
    import jax.numpy as jnp

    def program(n_sin: int, outer: int):
        def body(c, _):
            a, b = c
            for _ in range(n_sin):
                b = jnp.sin(b)
            return (a * 2.0, b), None  # the sines feed one output: one fusion, not duplicated

        inner = lambda c, _: (jax.lax.scan(body, c, None, length=7)[0], None)  # noqa: E731
        f = lambda x, y: jax.lax.scan(inner, (x, y), None, length=outer)[0]  # noqa: E731
        return hlo.hlo_counts(jax.jit(f).lower(jnp.ones(3), jnp.ones(3)).compile().as_text())

    one, three = program(1, 1), program(3, 1)
    (l1,), (l3,) = ([lp for lp in c["loops"] if lp["innermost"]] for c in (one, three))
    assert l3["instructions"] - l1["instructions"] == 2, (l1, l3)
    assert l1["trips"] == 7 and l1["tuple_elements"] >= 3
    assert three["executed_instructions"] - one["executed_instructions"] == 7 * 2
    nested = program(1, 4)
    (ln,) = [lp for lp in nested["loops"] if lp["innermost"]]
    assert ln["instructions"] == l1["instructions"]
    assert nested["executed_instructions"] >= 4 * 7 * l1["instructions"]


@pytest.mark.slow
def test_reverse_mode_stores_a_carry_per_period_not_every_residual(short_run):
    """value+grad of a rollout without segments: the period is checkpointed, so the loops carry
    the period's state (tens of leaves) and not one stacked buffer per residual (810 leaves and
    1 231 thunks per period before the period was checkpointed)."""
    import jax

    from hydrojax.rollout import rollout

    r = short_run
    K = 64
    q_d = r.ref.q_d[: K + 1]
    loss = lambda g: jax.numpy.sum(rollout(r.model, g, q_d, r.rcfg).q ** 2)  # noqa: E731
    c = hlo.loop_summary(jax.jit(jax.value_and_grad(loss)).lower(r.gains).compile(), K)
    assert max(c["body_tuple_elements"]) < 300, c["body_tuple_elements"]
    assert c["thunks_per_period"] < 800, c["thunks_per_period"]
