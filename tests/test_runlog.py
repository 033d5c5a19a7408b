"""Logged runs: the CSV written by ``simulate --log`` and read by ``identify``."""

import numpy as np
import pytest

from hydrojax.io.runlog import LogError, columns, read_log, write_log


def _log(rng, K=20, n=6, pressures=True):
    t = np.arange(K) * 1e-3
    return t, rng.standard_normal((K, n)), rng.standard_normal((K, n)), rng.standard_normal((K, n)) * 1e6 if pressures else None


def test_round_trip_is_exact_and_atomic(tmp_path):
    rng = np.random.default_rng(0)
    t, q, u, P = _log(rng)
    path = write_log(tmp_path / "run.csv", t, q, u, P)
    lg = read_log(path, n=6)
    assert np.array_equal(lg.q, q) and np.array_equal(lg.u, u) and np.array_equal(lg.P_L, P)
    assert lg.L == pytest.approx(1e-3) and lg.n == 6
    assert [p.name for p in tmp_path.iterdir()] == ["run.csv"]  # no temporary file left
    write_log(tmp_path / "np.csv", t, q, u)
    assert read_log(tmp_path / "np.csv").P_L is None


def _write_raw(tmp_path, header, data):
    p = tmp_path / "bad.csv"
    p.write_text(",".join(header) + "\n" + "\n".join(",".join(str(x) for x in row) for row in data) + "\n")
    return p


def test_missing_column_is_named(tmp_path):
    rng = np.random.default_rng(1)
    t, q, u, _ = _log(rng, n=6, pressures=False)
    header = columns(6, False)
    keep = [i for i, h in enumerate(header) if h != "u_4"]
    p = _write_raw(tmp_path, [header[i] for i in keep], np.column_stack([t, q, u])[:, keep])
    with pytest.raises(LogError, match=r"missing columns \['u_4'\]"):
        read_log(p, n=6)


def test_wrong_joint_count_is_named(tmp_path):
    rng = np.random.default_rng(2)
    t, q, u, _ = _log(rng, n=7, pressures=False)
    p = write_log(tmp_path / "seven.csv", t, q, u)
    with pytest.raises(LogError, match=r"columns for 7 joints .*q_7.*, the arm has 6"):
        read_log(p, n=6)
    t, q, u, _ = _log(rng, n=5, pressures=False)
    p = write_log(tmp_path / "five.csv", t, q, u)
    with pytest.raises(LogError, match=r"missing columns \['q_6'\] \(the arm has 6 joints\)"):
        read_log(p, n=6)


def test_nan_and_bad_time_are_named(tmp_path):
    rng = np.random.default_rng(3)
    t, q, u, P = _log(rng)
    data = np.column_stack([t, q, u, P]).astype(object)
    data[5, 1 + 6 + 2] = "nan"  # u_3 of the 6th data row (file line 7)
    p = _write_raw(tmp_path, columns(6), data)
    with pytest.raises(LogError, match=r"line 7, column u_3: nan"):
        read_log(p, n=6)
    data = np.column_stack([t, q, u, P])
    data[9, 0] = data[8, 0]
    p = _write_raw(tmp_path, columns(6), data)
    with pytest.raises(LogError, match=r"line 11, column t: .*uniform and increasing"):
        read_log(p, n=6)
    with pytest.raises(LogError, match="log file not found"):
        read_log(tmp_path / "nope.csv")


@pytest.mark.slow
def test_simulate_writes_a_log_that_identify_reads(tmp_path, capsys):
    from experiments.commands import cli, simulate

    log = tmp_path / "run.csv"
    assert simulate.main(["--horizon", "0.05", "--log", str(log), "--out", str(tmp_path / "sim"), "--no-figures"]) == 0
    lg = read_log(log, n=6)
    assert lg.q.shape == (50, 6) and lg.P_L is not None and lg.L == pytest.approx(1e-3)
    assert np.all(np.diff(lg.q[:, 0]) != 0) or np.ptp(lg.q, axis=0).max() > 0  # the arm moved
    bad = tmp_path / "bad.csv"
    bad.write_text(log.read_text().replace("q_3,", "q_x,", 1))
    # a bad log or parameter is one line on the commands' one error path, exit 2
    assert cli.main(["identify", "--log", str(bad), "--out", str(tmp_path / "id")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hydrojax identify: ") and "unknown columns ['q_x']" in err
    assert cli.main(["identify", "--log", str(log), "--params", "beta_e,nope", "--out", str(tmp_path / "id")]) == 2
    assert "unknown parameter 'nope'" in capsys.readouterr().err
