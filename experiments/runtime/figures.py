"""Matplotlib figures of the commands (PNG), the one figures module.

Built on ``matplotlib.figure.Figure`` directly, not pyplot: no backend is chosen, no global
figure state is kept, and importing this module changes nothing for a user's own plots (a
``Figure`` saves through the Agg renderer whatever the session's backend is).
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

AXES = ("X", "Y", "Z")


def _save(fig, path):
    """Write ``fig`` to ``path`` atomically (temporary file, then rename) and close it."""
    from experiments.runtime.files import save_figure

    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def _subplots(*shape, **kw):
    fig = Figure(figsize=kw.pop("figsize", None))
    return fig, fig.subplots(*shape, **kw)


def circle(p_d, paths: dict, path, plane=((1, 0, 0), (0, 1, 0)), centre=None, exaggerate=None):
    """Target and simulated tool paths, in 3-D and in the circle's plane (paper Fig. 2).

    p_d: (K, 3) [m] target; paths: label → (K, 3) [m] simulated. ``exaggerate``: scale the radial
    deviation from the target in the in-plane view (errors are µm–mm on a 300 mm circle).
    """
    p_d = np.asarray(p_d)
    a, b = (np.asarray(x, float) for x in plane)
    c = p_d.mean(0) if centre is None else np.asarray(centre)
    fig = Figure(figsize=(11, 5))
    shown = {k: (p_d + exaggerate * (np.asarray(p) - p_d) if exaggerate else np.asarray(p)) for k, p in paths.items()}
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.plot(*p_d.T, "k--", lw=1, label="target")
    for label, p in shown.items():
        ax3.plot(*p.T, lw=1, label=label)
    half = 0.6 * np.max(np.ptp(p_d, axis=0))  # equal scales, so a circle looks like one
    for setter, ci in zip((ax3.set_xlim, ax3.set_ylim, ax3.set_zlim), c):
        setter(ci - half, ci + half)
    ax3.set_xlabel("X [m]")
    ax3.set_ylabel("Y [m]")
    ax3.set_zlabel("Z [m]")
    ax3.set_title("tool path" + (f" (deviation ×{exaggerate:g})" if exaggerate else ""))
    ax3.legend(fontsize=8)
    ax = fig.add_subplot(1, 2, 2)
    ax.plot((p_d - c) @ a * 1e3, (p_d - c) @ b * 1e3, "k--", lw=1, label="target")
    for label, p in shown.items():
        ax.plot((p - c) @ a * 1e3, (p - c) @ b * 1e3, lw=1, label=label)
    ax.set_aspect("equal")
    ax.set_xlabel("in-plane axis 1 [mm]")
    ax.set_ylabel("in-plane axis 2 [mm]")
    ax.set_title("in the circle's plane" + (f" (deviation ×{exaggerate:g})" if exaggerate else ""))
    ax.legend(fontsize=8)
    return _save(fig, path)


def errors(t, errs: dict, path):
    """Tool error per axis against time. t: (K,) [s]; errs: label → (K, 3) [mm]."""
    fig, axs = _subplots(3, 1, figsize=(9, 7), sharex=True)
    for label, e in errs.items():
        e = np.asarray(e)
        for i, ax in enumerate(axs):
            ax.plot(t, e[:, i], lw=0.8, label=label)
    for i, ax in enumerate(axs):
        ax.set_ylabel(f"{AXES[i]} error [mm]")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("t [s]")
    return _save(fig, path)


def actuators(t, u, P_L, *, path, u_max=None):
    """Valve currents [mA] and load pressures [bar] per joint. u, P_L: (K, n)."""
    u, P_L = np.asarray(u), np.asarray(P_L)
    fig, axs = _subplots(2, 1, figsize=(9, 6), sharex=True)
    for j in range(u.shape[1]):
        axs[0].plot(t, u[:, j], lw=0.8, label=f"J{j + 1}")
        axs[1].plot(t, P_L[:, j] / 1e5, lw=0.8, label=f"J{j + 1}")
    if u_max is not None:
        for s in (1, -1):
            axs[0].axhline(s * float(np.max(u_max)), color="k", ls=":", lw=0.8)
    axs[0].set_ylabel("valve current u [mA]")
    axs[1].set_ylabel("load pressure P_L [bar]")
    axs[1].set_xlabel("t [s]")
    for ax in axs:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=6)
    return _save(fig, path)


def loss_curve(history, path, ylabel="loss"):
    """Loss per iteration (log scale)."""
    fig, ax = _subplots(figsize=(6, 4))
    ax.semilogy(np.arange(len(history)), history, "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def stability(t, rho, eig_re, eig_im, path, title=None, worst_t=None):
    """Spectral radius of the one-period map along the task, and the eigenvalues of the worst
    point in the unit disc (``hydrojax.analysis.stability.analyse``)."""
    fig, (a1, a2) = _subplots(1, 2, figsize=(11, 4.5), gridspec_kw={"width_ratios": [1.6, 1]})
    rho = np.asarray(rho)
    a1.plot(t, rho, ".-", lw=1)
    a1.axhline(1.0, color="r", lw=1, ls="--", label="stability limit ρ = 1")
    if worst_t is not None:
        a1.axvline(worst_t, color="k", lw=0.8, ls=":", label="worst point")
    a1.set_xlabel("t [s]")
    a1.set_ylabel("spectral radius ρ of the one-period map")
    lo = min(rho.min(), 0.999)
    a1.set_ylim(lo - 0.1 * (rho.max() - lo + 1e-4), max(rho.max(), 1.0) + 0.1 * (rho.max() - lo + 1e-4))
    a1.legend(loc="best", fontsize=8)
    a1.grid(alpha=0.3)
    th = np.linspace(0, 2 * np.pi, 400)
    a2.plot(np.cos(th), np.sin(th), "k-", lw=0.8)
    re, im = np.asarray(eig_re), np.asarray(eig_im)
    inside = np.hypot(re, im) < 1
    a2.plot(re[inside], im[inside], "o", ms=4, mfc="none", label="|λ| < 1")
    a2.plot(re[~inside], im[~inside], "rx", ms=6, label="|λ| ≥ 1")
    a2.set_aspect("equal")
    a2.set_xlabel("Re λ")
    a2.set_ylabel("Im λ")
    a2.set_title("eigenvalues at the worst point", fontsize=9)
    a2.legend(loc="lower left", fontsize=8)
    a2.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def loop_margins(f_hz, Lj, margins_j: dict, t, disk, pm_along: dict, path, joint="", worst_t=None):
    """The worst loop at the worst point, and the margins along the task (``hydrojax.analysis.margins``).

    f_hz: (F,) [Hz]; Lj: (F,) complex loop-at-a-time transfer (negative-feedback convention);
    margins_j: that loop's margins (``loop_margins``' per-joint dict, crossovers included);
    t: (P,) [s]; disk: (P,) MIMO disk margin; pm_along: joint → (P,) phase margin [deg]."""
    f, Lj = np.asarray(f_hz), np.asarray(Lj)
    fig = Figure(figsize=(12, 8))
    gs = fig.add_gridspec(2, 2)
    am, aph = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[1, 0])
    an, at = fig.add_subplot(gs[0, 1]), fig.add_subplot(gs[1, 1])
    mag = 20 * np.log10(np.abs(Lj))
    ph = np.degrees(np.unwrap(np.angle(Lj)))
    ph -= 360.0 * np.round((ph[np.argmin(np.abs(mag))] - (-180.0 + (margins_j["pm_deg"] or 0.0))) / 360.0)
    am.semilogx(f, mag, lw=1.2)
    am.axhline(0.0, color="k", lw=0.8)
    aph.semilogx(f, ph, lw=1.2)
    for k in range(-3, 2):
        aph.axhline(-180.0 + 360.0 * k, color="r", lw=0.8, ls="--")
    if margins_j.get("fc_hz"):
        fc = margins_j["fc_hz"]
        am.axvline(fc, color="g", lw=0.8, ls=":")
        aph.axvline(fc, color="g", lw=0.8, ls=":", label=f"PM {margins_j['pm_deg']:.1f} deg at {fc:.2f} Hz")
    if margins_j.get("gm_f_hz"):
        fg = margins_j["gm_f_hz"]
        am.axvline(fg, color="m", lw=0.8, ls=":", label=f"GM {margins_j['gm_db']:.1f} dB at {fg:.1f} Hz")
        aph.axvline(fg, color="m", lw=0.8, ls=":")
    am.set_ylabel("|L| [dB]")
    am.set_title(f"{joint}: loop broken at its valve current, the others closed", fontsize=9)
    am.grid(alpha=0.3, which="both")
    if margins_j.get("gm_f_hz"):
        am.legend(fontsize=8)
    aph.set_ylabel("arg L [deg]")
    aph.set_xlabel("f [Hz]")
    aph.grid(alpha=0.3, which="both")
    aph.set_ylim(max(ph.min(), -540) - 20, min(ph.max(), 180) + 20)
    if margins_j.get("fc_hz"):
        aph.legend(fontsize=8)
    th = np.linspace(0, 2 * np.pi, 400)
    an.plot(-1 + np.cos(th), np.sin(th), "k-", lw=0.6, label="|1 + L| = 1")
    a = margins_j["disk_margin"]
    # the symmetric disk margin α_j as the disk L must avoid: the critical points −1/f of the
    # perturbed loop f L, f = (2 + δ)/(2 − δ), |δ| ≤ α, fill the disk through −(2+α)/(2−α) and −(2−α)/(2+α)
    if a < 2:
        lo, hi = -(2 + a) / (2 - a), -(2 - a) / (2 + a)
        an.plot((lo + hi) / 2 + (hi - lo) / 2 * np.cos(th), (hi - lo) / 2 * np.sin(th), "r--", lw=0.8,
                label=f"disk margin {a:.3f}")
    keep = np.abs(Lj) < 4
    an.plot(Lj.real[keep], Lj.imag[keep], ".", ms=1.5, label="L(e^{iωL}), |L| < 4")
    an.plot([-1], [0], "r+", ms=10)
    an.set_xlim(-3, 1)
    an.set_ylim(-2, 2)
    an.set_aspect("equal")
    an.set_xlabel("Re L")
    an.set_ylabel("Im L")
    an.set_title("Nyquist near −1", fontsize=9)
    an.legend(fontsize=7, loc="lower right")
    an.grid(alpha=0.3)
    t = np.asarray(t)
    at.plot(t, np.asarray(disk), "k.-", lw=1, label="MIMO disk margin")
    at.set_ylim(0.0, 1.3 * float(np.max(disk)))
    at.set_ylabel("disk margin α [-]")
    at.set_xlabel("t [s]")
    at2 = at.twinx()
    for name, pm in pm_along.items():
        at2.plot(t, pm, "-", lw=0.9, label=f"PM {name}")
    at2.set_ylabel("phase margin [deg]")
    if worst_t is not None:
        at.axvline(worst_t, color="k", lw=0.8, ls=":")
    h1, l1 = at.get_legend_handles_labels()
    h2, l2 = at2.get_legend_handles_labels()
    at.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
    at.grid(alpha=0.3)
    at.set_title("along the task", fontsize=9)
    return _save(fig, path)


def loss_vs_time(curves: dict, path, title=None):
    """Best loss so far against wall time, one line per method; curves: label → (seconds, best)."""
    fig, ax = _subplots(figsize=(7.5, 4.5))
    for label, (t, best) in curves.items():
        ax.step(t, best, where="post", label=label)
    ax.set_xlabel("wall time after compilation [s]")
    ax.set_ylabel("best loss so far [mm-equivalent]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path)


def identification(t, logged, before, *, after, path, joint_names=None):
    """Logged against replayed joint positions, before (nominal) and after the fit, per joint,
    as deviations from the logged start of each window. t: (B, W) [s]; logged, before, after:
    (B, W, n) [rad or m]; windows are drawn one after another (gaps between logs are real)."""
    logged, before, after = (np.asarray(x) for x in (logged, before, after))
    t = np.asarray(t)
    n = logged.shape[-1]
    fig, axs = _subplots(n, 2, figsize=(12, 1.8 * n + 1), sharex=True, squeeze=False)
    for j in range(n):
        name = joint_names[j] if joint_names else f"J{j + 1}"
        for b in range(t.shape[0]):
            lab = (lambda s: s if b == 0 else None)
            axs[j, 0].plot(t[b], logged[b, :, j], "k", lw=0.8, label=lab("logged"))
            axs[j, 0].plot(t[b], before[b, :, j], "C3", lw=0.8, ls="--", label=lab("nominal plant"))
            axs[j, 0].plot(t[b], after[b, :, j], "C0", lw=0.8, label=lab("identified plant"))
            axs[j, 1].plot(t[b], (before[b, :, j] - logged[b, :, j]) * 1e3, "C3", lw=0.8, label=lab("nominal"))
            axs[j, 1].plot(t[b], (after[b, :, j] - logged[b, :, j]) * 1e3, "C0", lw=0.8, label=lab("identified"))
        axs[j, 0].set_ylabel(f"{name}\n[rad or m]", fontsize=8)
        axs[j, 1].set_ylabel("replay − log\n[mrad or mm]", fontsize=8)
        for ax in axs[j]:
            ax.grid(alpha=0.3)
    axs[0, 0].set_title("joint positions: log and open-loop replay of its currents")
    axs[0, 1].set_title("replay error")
    axs[0, 0].legend(fontsize=7)
    axs[0, 1].legend(fontsize=7)
    axs[-1, 0].set_xlabel("t [s]")
    axs[-1, 1].set_xlabel("t [s]")
    return _save(fig, path)


def error_cdf(results: dict, path):
    """CDF over plants of the RMS and max tool error per axis, one curve per gain set.

    results: label → per-plant arrays (``tuning.montecarlo.evaluate``: rms, max (N, 3) [mm],
    diverged (N,)); a diverged plant is left out of the curve, which then never reaches 1."""
    fig, axs = _subplots(2, 3, figsize=(13, 7), sharey=True)
    for r, stat in enumerate(("rms", "max")):
        for c, a in enumerate(AXES):
            ax = axs[r, c]
            for label, res in results.items():
                e = np.sort(np.asarray(res[stat])[:, c])
                e = e[np.isfinite(e)]
                N = len(res["diverged"])
                if e.size:
                    ax.step(e, np.arange(1, e.size + 1) / N, where="post", label=label)
            ax.set_xscale("log")
            ax.set_xlabel(f"{stat.upper()} error {a} [mm]")
            ax.grid(True, which="both", alpha=0.3)
            if c == 0:
                ax.set_ylabel("fraction of plants")
    axs[0, 0].legend(fontsize=8)
    fig.suptitle("Tool error over sampled plants (CDF; diverged plants never reach 1)")
    return _save(fig, path)


def error_vs_params(results: dict, factors: dict, path):
    """Max tool error (worst axis) of every plant against each sampled parameter, one colour per
    gain set, diverged plants as black crosses at the top. results: as ``error_cdf``; factors:
    name → (N,) or per joint (N, n) draws (``tuning.plants.sample_factors``; per joint: their
    mean is the abscissa)."""
    names = list(factors)
    cols = min(5, len(names))
    rows = -(-len(names) // cols)
    fig, axs = _subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), sharey=True, squeeze=False)
    for i, name in enumerate(names):
        ax = axs[i // cols, i % cols]
        x = np.asarray(factors[name])
        x = x.mean(axis=1) if x.ndim == 2 else x
        for label, res in results.items():
            div = np.asarray(res["diverged"])
            y = np.where(div, np.nan, np.max(np.nan_to_num(np.asarray(res["max"]), nan=0.0), axis=1))
            ax.scatter(x[~div], y[~div], s=4, alpha=0.5, label=label)
            if div.any():
                ax.scatter(x[div], np.full(div.sum(), np.nanmax(y) if np.isfinite(y).any() else 1.0), marker="x", s=12,
                           c="k")
        unit = "kg" if name == "payload" else ("factor, mean over joints" if np.asarray(factors[name]).ndim == 2 else "factor")
        ax.set_xlabel(f"{name} [{unit}]", fontsize=8)
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel("max error, worst axis [mm]")
    for j in range(len(names), rows * cols):
        axs[j // cols, j % cols].axis("off")
    axs[0, 0].legend(fontsize=7, markerscale=3)
    fig.suptitle("Max tool error against each uncertain parameter (x: diverged)")
    return _save(fig, path)


def close_loop(rms_3d: dict, path):
    """Each hidden plant's RMS 3-D tool error under each gain set, bars side by side per plant
    (``experiments.studies.close_loop``). rms_3d: label → (N,) [mm], one value per plant (a
    diverged run: inf or NaN, drawn as a cross at the top)."""
    labels = list(rms_3d)
    vals = np.asarray([rms_3d[k] for k in labels], dtype=float)  # (sets, N)
    n_sets, N = vals.shape
    ok = np.isfinite(vals)
    top = 1.1 * np.max(vals[ok]) if ok.any() else 1.0
    fig, ax = _subplots(1, 1, figsize=(max(6.0, 0.9 * N + 2.0), 4.2))
    width = 0.8 / n_sets
    x = np.arange(N)
    for s, label in enumerate(labels):
        xs = x - 0.4 + width * (s + 0.5)
        ax.bar(xs[ok[s]], vals[s][ok[s]], width, label=label, color=f"C{s}")
        if (~ok[s]).any():
            ax.scatter(xs[~ok[s]], np.full((~ok[s]).sum(), top), marker="x", color=f"C{s}", zorder=3)
    ax.set_xticks(x)
    ax.set_xticklabels([str(i) for i in range(N)])
    ax.set_xlabel("hidden plant")
    ax.set_ylabel("RMS 3-D tool error [mm]")
    ax.set_ylim(0, top * 1.05)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Gain sets on each hidden plant, whole task, encoder noise on (x: diverged)")
    return _save(fig, path)


def front(rows: list, path):
    """The accuracy–margin front of ``hydrojax tune --front``: per controller (feed-forward kind),
    the held-out p95 of the max error and the nominal 3-D RMS error against the smallest phase
    margin the tuned gains met along the task, each point labelled with its target; the default
    gains of each controller as an open marker."""
    fig, (a1, a2) = _subplots(1, 2, figsize=(11, 4.2))
    kinds = list(dict.fromkeys(r["feedforward"] for r in rows))
    for i, kind in enumerate(kinds):
        rs = [r for r in rows if r["feedforward"] == kind and r.get("pm_met_deg") is not None]
        if not rs:
            continue
        col = f"C{i}"
        x = [r["pm_met_deg"] for r in rs]
        for ax, key, lab in ((a1, "heldout_max_p95_mm", "held-out p95 of max error [mm]"),
                             (a2, "nominal_rms_3d_mm", "nominal 3-D RMS error [mm]")):
            y = [r.get(key) for r in rs]
            ax.plot(x, [np.nan if v is None else v for v in y], "o-", color=col, label=f"feed-forward {kind}")
            for xi, yi, r in zip(x, y, rs):
                if yi is not None:
                    ax.annotate(f"{r['pm_target_deg']:g}°", (xi, yi), textcoords="offset points", xytext=(4, 4),
                                fontsize=7, color=col)
            d = rs[0].get("defaults", {})
            if d.get(key) is not None and d.get("pm_met_deg") is not None:
                ax.plot([d["pm_met_deg"]], [d[key]], "s", mfc="none", color=col, label=f"defaults ({kind})")
            ax.set_xlabel("smallest phase margin met along the task [deg]")
            ax.set_ylabel(lab)
            ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=8)
    a1.set_title("accuracy against margin: pick a point")
    return _save(fig, path)


def margins_figure(run, gains, lm: dict, path):
    """The worst loop's Bode and Nyquist plots at the worst point and the margins along the task
    (``loop_margins``)."""
    import jax
    import numpy as np

    from hydrojax.analysis import response, stability

    names = list(run.model.body.joint_names)
    ops = stability.operating_points(run.model, run.ref.q_d, run.rcfg, n_points=len(lm["t_s"]))
    w = lm["worst"]["index"]
    op = jax.tree.map(lambda x: x[w], ops)
    f = response.frequency_grid(run.rcfg.L)
    Lj = response.loop_response(run.model, gains, run.rcfg, op=op, f_hz=f)
    j = worst_loop(lm)
    return loop_margins(f, Lj[:, names.index(j)], lm["worst"]["joints"][j], lm["t_s"], lm["disk_margin"],
                                {k: np.asarray([np.nan if x is None else x for x in v["pm_deg"]], float)
                                 for k, v in lm["joints"].items()}, path, joint=j,
                                worst_t=lm["worst"]["t_s"])


def worst_loop(lm: dict) -> str:
    """The joint whose loop has the smallest loop-at-a-time disk margin at the worst point."""
    joints = lm["worst"]["joints"]
    return min(joints, key=lambda k: joints[k]["disk_margin"])
