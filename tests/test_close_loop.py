"""The closing-the-loop study (experiments/studies/close_loop.py): its reductions on made-up
tables, its loop under Ctrl-C with the costly stages faked, and the multi-plant path end to end
on a tiny task (two hidden plants, a few hundred control periods, one tuning iteration)."""

from __future__ import annotations

import json
import math
import os
import signal
import types

import jax
import numpy as np
import pytest

from experiments.runtime import session
from experiments.runtime import figures, errors, files
from experiments.studies import close_loop as cl

SHORT = "[task]\nrevolutions = 0.002\nramp = 0.05\n"  # ~0.2 s of the circle (tests/test_fuzz_cli.py's)
# the end-to-end run without the hidden plants' valve play and friction: the same study path,
# half its compile time (the identified plant's value+grad 23 s against 51 s, its identification
# 26 s against 63 s; 2026-12-20, 2-core CPU)
LINEAR_STUDY = "[montecarlo.plant]\ndead_zone = false\nhysteresis = false\nfriction = false\n"


def _errors(rms, mx, rms_3d):
    return {"rms": dict(zip("xyz", rms)), "max": dict(zip("xyz", mx)), "rms_3d": rms_3d}


def test_medians_winner_and_summary_count_a_diverged_run_as_the_worst(tmp_path):
    nan = math.nan
    per = [{"a": _errors((1, 2, 3), (4, 5, 6), 4.0), "b": _errors((0.5, 1, 1), (2, 2, 2), 1.5)},
           {"a": _errors((2, 2, 2), (3, 3, 3), 3.5), "b": _errors((nan,) * 3, (nan,) * 3, nan)},  # b diverged
           {"a": _errors((3, 1, 1), (5, 5, 5), 3.3), "b": _errors((1, 1, 1), (1, 1, 1), 1.7)}]
    med = cl.medians(per)
    assert med["a"]["rms"]["x"] == 2.0 and med["a"]["max"]["z"] == 5.0 and med["a"]["rms_3d"] == 3.5
    assert med["b"]["rms_3d"] == 1.7 and med["b"]["rms"]["x"] == 1.0  # the diverged plant sorts last, not first
    assert [cl.winner(p) for p in per] == ["b", "a", "b"]
    rows = [{"index": i, "errors_mm": p, "winner": cl.winner(p), "identified_beats_nominal": i != 1}
            for i, p in enumerate(per)]
    text = cl.summary_text(rows, med)
    assert "on 2 of 3 plants" in text and "RMS 3-D" in text and " inf " in text
    path = figures.close_loop({k: [cl.table1_entry(p[k], "rms_3d", None) for p in per] for k in med}, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 1000 and path.endswith("f.png")


@pytest.mark.slow
def test_two_hidden_plants_end_to_end(tmp_path, capsys, monkeypatch):
    """--plants 2: results.json after each plant, per-plant Table 1 of every gain set, medians
    that are the medians of the per-plant values, the nominal gains tuned once and the same object
    on every plant, one compiled value+grad for both identified plants, the figure."""
    (tmp_path / "c.toml").write_text(SHORT + LINEAR_STUDY)
    out = tmp_path / "o"
    monkeypatch.setattr(cl, "NAMES", ("beta_e", "payload"))  # a small identification: compiled in seconds
    seen, calls, made = [], {}, []
    real_evaluate, real_make_tuner = cl.evaluate_on, cl.make_tuner

    def evaluate_on(hidden, gain_sets, *a):
        done = json.loads((out / "results.json").read_text())["plants_done"] if seen else 0
        seen.append((dict(gain_sets), done))  # results.json on disk holds every plant before this one
        return real_evaluate(hidden, gain_sets, *a)

    def make_tuner(model0, ref, rcfg, *a):
        tune, desc = real_make_tuner(model0, ref, rcfg, *a)
        name = ("nominal", "identified")[len(made)]  # the study makes the nominal tuner first
        made.append(name)

        def counted(model, log=None):
            calls[name] = calls.get(name, 0) + 1
            return tune(model, log=log)
        return counted, desc

    monkeypatch.setattr(cl, "evaluate_on", evaluate_on)
    monkeypatch.setattr(cl, "make_tuner", make_tuner)
    rc = session.run_study("close_loop", ["--config", str(tmp_path / "c.toml"), "--plants", "2", "--log-horizon", "0.1",
                                      "--window", "20", "--max-windows", "2", "--iterations", "1",
                                      "--tune-horizon", "full", "--experiment", "task", "--guard-draws", "0",
                                      "--out", str(out)])
    jax.config.update("jax_enable_x64", True)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    doc = json.loads((out / "results.json").read_text(), parse_constant=lambda c: pytest.fail(c))
    assert doc["plants"] == doc["plants_done"] == 2 and doc["interrupted"] is None
    assert [p["index"] for p in doc["per_plant"]] == [0, 1]
    assert [d for _, d in seen] == [0, 1]  # written after plant 0, before plant 1 was evaluated
    assert made == ["nominal", "identified"] and calls == {"nominal": 1, "identified": 2}
    assert seen[0][0][cl.NOMINAL] is seen[1][0][cl.NOMINAL]  # one gain set tuned on nominal, for both plants
    assert seen[0][0][cl.IDENTIFIED] is not seen[1][0][cl.IDENTIFIED]
    assert doc["per_plant"][0]["factors"] != doc["per_plant"][1]["factors"]  # two different hidden plants
    assert doc["per_plant"][1]["tuned"][cl.IDENTIFIED]["traces"] == 1  # plant 1 reused plant 0's program
    labels = [cl.DEFAULTS, cl.NOMINAL, cl.IDENTIFIED]
    for p in doc["per_plant"]:
        assert list(p["table1_on_hidden"]) == labels
        assert p["winner"] == min(labels, key=lambda k: p["errors_mm"][k]["rms_3d"])
        assert p["identification"]["summary"]["unknowns"] == len(p["identification"]["parameters"]) > 0
        assert (out / f"hidden_run_{p['index']}.csv").exists() and (out / f"identified_{p['index']}.toml").exists()
        assert json.loads((out / f"posterior_{p['index']}.json").read_text())["labels"]
    for k in labels:
        for stat, axis in cl.STATS:
            vals = [p["errors_mm"][k][stat] if axis is None else p["errors_mm"][k][stat][axis] for p in doc["per_plant"]]
            got = doc["medians"][k][stat] if axis is None else doc["medians"][k][stat][axis]
            assert got == pytest.approx(float(np.median(vals)), rel=1e-12), (k, stat, axis)
    assert sum(doc["wins"].values()) == 2
    beats = sum(p["errors_mm"][cl.IDENTIFIED]["rms_3d"] < p["errors_mm"][cl.NOMINAL]["rms_3d"] for p in doc["per_plant"])
    assert doc["identified_beats_nominal"] == beats
    assert doc["tuned_on_nominal"]["gains"]["m_bar"] and "provenance" in doc
    assert len(doc["wall_s"]["per_plant"]) == 2
    assert (out / "close_loop.png").stat().st_size > 1000
    assert f"beats tuned on nominal (RMS 3-D) on {beats} of 2 plants" in captured.out


def _fake_stages(monkeypatch, make_tuner, on_evaluate=lambda seen: None) -> list:
    """The study's costly stages faked: ``make_tuner``, no logged run, an identification of the
    payload alone (200 of 250 kg), the identified model the nominal one, and an evaluation giving
    gain set i an RMS 3-D error of 1 + i mm (``on_evaluate(seen)`` first, e.g. a Ctrl-C). Returns
    the list of the gain sets evaluated, plant after plant."""
    import tuning.identify as idf

    row = {"name": "payload", "parameter": "payload", "joint": None, "nominal": 250.0, "estimate": 200.0,
           "factor": 0.8, "ci95": [190.0, 210.0], "determined": True}
    ident = types.SimpleNamespace(table=[row], skipped={}, fit={"windows": 1, "iterations": [1]}, sigma_q=[0.0] * 6,
                                  cov=None)
    seen = []

    def evaluate_on(hidden, gain_sets, *a):
        seen.append(gain_sets)
        on_evaluate(seen)
        e = lambda v: {"errors_mm": {"rms": dict.fromkeys("xyz", v), "max": dict.fromkeys("xyz", 2 * v), "rms_3d": v}}  # noqa: E731
        return {k: e(1.0 + i) for i, k in enumerate(gain_sets)}

    monkeypatch.setattr(cl, "make_tuner", make_tuner)
    monkeypatch.setattr(cl, "logged_run", lambda *a, **k: None)
    monkeypatch.setattr(cl, "evaluate_on", evaluate_on)
    monkeypatch.setattr(idf, "identify", lambda *a, **k: ident)
    monkeypatch.setattr(idf, "identified_model", lambda model, res: model)
    return seen


def test_ctrl_c_keeps_the_plants_done(tmp_path, capsys, monkeypatch):
    """The study's loop with its costly stages faked (tuning, logged run, identification,
    evaluation): a Ctrl-C in plant 1's evaluation leaves results.json with plant 0 (and its
    medians), says what was kept, exit 130; the nominal gains were tuned once."""

    (tmp_path / "c.toml").write_text(SHORT)
    out, tuned = tmp_path / "o", []

    def make_tuner(model0, ref, rcfg, gains0, *a):
        def tune(model, log=None):
            g = type(gains0)(*(x * (1.0 + 0.1 * len(tuned)) for x in gains0))  # a new gain set per call
            tuned.append(g)
            return g, types.SimpleNamespace(stopped="iterations", iterations=1, evaluations=2, compile_s=0.0, traces=1)
        return tune, {"horizon": "windows"}

    def ctrl_c(seen):
        if len(seen) == 2:
            os.kill(os.getpid(), signal.SIGINT)  # inside the study's abortable evaluation: dropped at once

    seen = _fake_stages(monkeypatch, make_tuner, ctrl_c)
    rc = session.run_study("close_loop", ["--config", str(tmp_path / "c.toml"), "--plants", "3", "--experiment", "task",
                                      "--guard-draws", "0", "--out", str(out)])
    jax.config.update("jax_enable_x64", True)
    err = capsys.readouterr().err
    assert rc == errors.EXIT_INTERRUPTED, err
    assert "1 of 3 plants done" in err.strip().splitlines()[-1] and "Traceback" not in err, err
    doc = json.loads((out / "results.json").read_text())
    assert doc["plants_done"] == 1 and [p["index"] for p in doc["per_plant"]] == [0]
    assert doc["interrupted"] == {"during": "the evaluation on plant 1", "plant": 1}
    assert doc["medians"][cl.DEFAULTS]["rms_3d"] == 1.0 and doc["wins"] == {cl.DEFAULTS: 1, cl.NOMINAL: 0, cl.IDENTIFIED: 0}
    assert len(tuned) == 3 and seen[0][cl.NOMINAL] is seen[1][cl.NOMINAL] is tuned[0]  # nominal once, then one per plant
    assert not (out / "close_loop.png").exists() and not (out / files.LOCK_NAME).exists()


def test_coverage_table_counts_the_determined_rows_and_their_median_z():
    def row(param, joint, inside, z, det=True):
        return {"parameter": param, "name": f"{param}[{joint}]", "determined": det, "true_inside_ci95": inside, "z": z}

    per = [{"identification": {"parameters": [row("beta_e", 1, True, 0.5), row("beta_e", 2, False, -3.0),
                                              row("payload", 0, True, 1.0), row("C_tm", 1, False, 9.0, det=False)]}},
           {"identification": {"parameters": [row("beta_e", 1, True, -1.5), row("payload", 0, False, 2.5)]}}]
    tab = cl.coverage_table(per)
    assert tab["beta_e"] == {"determined": 3, "covered": 2, "median_abs_z": 1.5}
    assert tab["payload"] == {"determined": 2, "covered": 1, "median_abs_z": 1.75}
    assert "C_tm" not in tab  # never determined: not counted
    assert tab["all"]["determined"] == 5 and tab["all"]["covered"] == 3 and tab["all"]["median_abs_z"] == 1.5
    assert "beta_e" in cl.coverage_text(tab)


def test_first_and_nominal_gains_share_a_study(tmp_path, capsys, monkeypatch):
    """--first 1 --plants 3: plants 1 and 2 of the seed's sample (the factors of a whole run's
    plants 1 and 2); --nominal-gains: that file's gains are the 'tuned on nominal' set on every
    plant, and the study tunes nothing on the nominal plant; --retune-from nominal: each retune
    starts from them. Costly stages faked as above."""
    from experiments.runtime import build, config, gains_io

    (tmp_path / "c.toml").write_text(SHORT)
    cfg = config.load(str(tmp_path / "c.toml"))
    run = build.build(cfg)
    g_file = type(run.gains)(*(x * 1.25 for x in run.gains))
    gains_io.save_gains(tmp_path / "g.json", g_file, run.rcfg.L, joint_names=run.model.body.joint_names)
    out, tuned = tmp_path / "o", []

    def make_tuner(model0, ref, rcfg, gains0, *a):
        def tune(model, log=None):
            tuned.append(model)
            return gains0, types.SimpleNamespace(stopped="iterations", iterations=1, evaluations=2, compile_s=0.0, traces=1)
        return tune, {"horizon": "windows"}

    seen = _fake_stages(monkeypatch, make_tuner)
    rc = session.run_study("close_loop", ["--config", str(tmp_path / "c.toml"), "--plants", "3", "--first", "1",
                                          "--nominal-gains", str(tmp_path / "g.json"), "--retune-from", "nominal",
                                          "--experiment", "task",
                                          "--guard-draws", "0", "--out", str(out), "--no-figure"])
    jax.config.update("jax_enable_x64", True)
    assert rc == 0, capsys.readouterr().err
    doc = json.loads((out / "results.json").read_text())
    assert doc["first"] == 1 and doc["plants"] == doc["plants_done"] == 2
    assert [p["index"] for p in doc["per_plant"]] == [1, 2]
    _, factors = cl.hidden_plants(run.model, cfg["montecarlo"], cl.SEED, N=3)
    assert [p["factors"] for p in doc["per_plant"]] == json.loads(json.dumps(factors[1:]))
    assert len(tuned) == 2  # one tuning per plant on its identified model, none on the nominal plant
    for g in seen:  # the file's gains, and (--retune-from nominal) the start of each retune
        np.testing.assert_allclose(np.asarray(g[cl.NOMINAL].m_bar), np.asarray(g_file.m_bar), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(g[cl.IDENTIFIED].m_bar), np.asarray(g_file.m_bar), rtol=1e-12)
        assert not np.allclose(np.asarray(g[cl.DEFAULTS].m_bar), np.asarray(g_file.m_bar))
    assert doc["tuned_on_nominal"]["file"] == str(tmp_path / "g.json")
    # a --first past the last plant, a missing gains file: one line each, exit 2
    for extra, said in ((["--first", "3"], "--first"), (["--nominal-gains", str(tmp_path / "none.json")], "none.json")):
        rc = session.run_study("close_loop", ["--config", str(tmp_path / "c.toml"), "--plants", "3", "--out",
                                              str(tmp_path / "o2"), *extra])
        err = capsys.readouterr().err
        assert rc == errors.EXIT_USAGE and said in err and "Traceback" not in err, err


def test_merge_of_shares_is_the_whole_study(tmp_path, capsys, monkeypatch):
    """--merge of two shares (plants 0, and 1..2 with --first 1) gives the whole study's plants,
    medians, wins and coverage (a run of all three: the same, the stages faked as above and
    deterministic); shares of two commits, overlapping shares, a missing share: one line, exit 2."""
    prov = {"commit": "a" * 40, "dirty": False, "command": "x", "date": "d", "cpu": "c", "cores": 2}
    monkeypatch.setattr(files, "provenance", lambda: dict(prov))

    def make_tuner(model0, ref, rcfg, gains0, *a):
        def tune(model, log=None):
            return gains0, types.SimpleNamespace(stopped="iterations", iterations=1, evaluations=2, compile_s=0.0, traces=1)
        return tune, {"horizon": "windows"}

    _fake_stages(monkeypatch, make_tuner)
    (tmp_path / "c.toml").write_text(SHORT)
    base = ["--config", str(tmp_path / "c.toml"), "--experiment", "task", "--guard-draws", "0", "--no-figure"]

    def study(out, *extra):
        rc = session.run_study("close_loop", [*base, "--out", str(tmp_path / out), *extra])
        jax.config.update("jax_enable_x64", True)
        return rc, capsys.readouterr()

    assert study("s1", "--plants", "1")[0] == 0
    assert study("s2", "--plants", "3", "--first", "1")[0] == 0
    assert study("all", "--plants", "3")[0] == 0
    rc, cap = study("m", "--merge", str(tmp_path / "s1"), str(tmp_path / "s2"))
    assert rc == 0, cap.err
    m = json.loads((tmp_path / "m" / "results.json").read_text())
    whole = json.loads((tmp_path / "all" / "results.json").read_text())
    assert [p["index"] for p in m["per_plant"]] == [0, 1, 2] and m["plants"] == m["plants_done"] == 3
    for key in ("medians", "wins", "identified_beats_nominal", "coverage"):
        assert m[key] == whole[key], key
    assert [p["factors"] for p in m["per_plant"]] == [p["factors"] for p in whole["per_plant"]]
    assert m["provenance"]["commit"] == prov["commit"] and len(m["shares"]) == 2
    # not one study: another commit; overlapping shares; a share that is not there
    prov["commit"] = "b" * 40
    assert study("s3", "--plants", "3", "--first", "2")[0] == 0
    for dirs, said in (([tmp_path / "s1", tmp_path / "s3"], "one clean commit"),
                       ([tmp_path / "s2", tmp_path / "all"], "overlap"),
                       ([tmp_path / "s1", tmp_path / "nothing"], "not a readable results.json")):
        rc, cap = study("m2", "--merge", *map(str, dirs))
        assert rc == errors.EXIT_USAGE and said in cap.err and "Traceback" not in cap.err, cap.err
