"""Design of an identification experiment: per-joint multi-sines around a pose, within the
joints' range and speed.

Each joint j gets its own harmonics of the record's base frequency f0 = 1 / T (T the sine part's
duration): the harmonics k f0 in [f_min, f_max] are dealt to the joints in turn (j, j + n, ...),
so no two joints share a frequency and their effects separate in the data (an orthogonal
multi-sine, Pintelon & Schoukens, *System Identification: A Frequency Domain Approach*, 2nd ed.,
ch. 2 and 5). Phases by Schroeder's rule φ_k = −π k (k − 1) / F (a low crest factor: much
signal power for a given peak). The sum is faded in and out with the quintic smoothstep over
``fade`` seconds, so the experiment starts and ends at rest at the pose.

Amplitude per joint: the largest with the peak excursion within ``range_fraction`` of the room
to the nearer joint limit and the peak speed within ``speed_fraction`` of the no-load speed (the
valve fully open; the rest of the valve is left to the controller's feedback). The caller checks
the valve currents on a simulation and scales down (``experiments.commands.excite``).
"""

from __future__ import annotations

import math

import numpy as np


def smoothstep(s):
    """Quintic smoothstep 10s³ − 15s⁴ + 6s⁵ of s clipped to [0, 1] (C², 0 → 1)."""
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def multisine(K: int, L: float, n: int, *, f_min: float, f_max: float, fade: float, lines: int = 8):
    """Unit multi-sines (module doc): t (K+1,) [s] and x (K+1, n) with peak |x_j| = 1, zero
    at both ends (faded), and the joints' frequencies [Hz] (list of n arrays). K periods of L [s];
    at most ``lines`` harmonics per joint in [f_min, f_max] [Hz]."""
    T = K * L
    if not (0 < f_min < f_max):
        raise ValueError(f"excitation band: need 0 < f_min < f_max, got {f_min}, {f_max} Hz")
    if not 2 * fade < T:
        raise ValueError(f"excitation of {T:g} s is too short for fades of {fade:g} s at both ends")
    Ts = T - fade  # the sines' own period: the fades overlap its ends by half each
    ks = np.arange(max(1, math.ceil(f_min * Ts)), math.floor(f_max * Ts) + 1)
    if ks.size < n:
        raise ValueError(f"excitation: {ks.size} harmonics of 1/{Ts:g} s in [{f_min:g}, {f_max:g}] Hz for {n} joints: "
                         "lengthen it or widen the band")
    t = np.arange(K + 1) * L
    w = smoothstep(t / fade) * smoothstep((T - t) / fade)
    x = np.zeros((K + 1, n))
    freqs = []
    for j in range(n):
        kj = ks[j::n]
        if kj.size > lines:  # spread the joint's lines over its band
            kj = kj[np.unique(np.round(np.linspace(0, kj.size - 1, lines)).astype(int))]
        F = kj.size
        ph = -np.pi * np.arange(1, F + 1) * np.arange(F) / F
        s = np.sum(np.sin(2 * np.pi * np.outer(t, kj / Ts) + ph), axis=1) * w
        x[:, j] = s / np.max(np.abs(s))
        freqs.append(kj / Ts)
    return t, x, freqs


def amplitudes(x, L: float, q_c, q_min, q_max, v_max, range_fraction: float, speed_fraction: float):
    """(n,) [rad or m] amplitude per joint for unit signals x (K+1, n) sampled every L [s] around
    the pose q_c (n,): peak excursion ≤ range_fraction · min(q_c − q_min, q_max − q_c), peak speed
    ≤ speed_fraction · v_max (n,) [rad/s or m/s] (no-load speed). ValueError when the pose is at a
    limit (no room)."""
    room = np.minimum(np.asarray(q_c) - q_min, q_max - np.asarray(q_c))
    if np.any(room <= 0):
        j = int(np.flatnonzero(room <= 0)[0])
        raise ValueError(f"excitation: joint {j + 1} of the pose is at or beyond its limit (no room to move)")
    peak_v = np.max(np.abs(np.diff(x, axis=0)), axis=0) / L
    return np.minimum(range_fraction * room, speed_fraction * np.asarray(v_max) / np.maximum(peak_v, 1e-12))


def design(model, q_c, L: float, *, duration: float, f_min: float = 0.2, f_max: float = 2.0,
           range_fraction: float = 0.3, speed_fraction: float = 0.2):
    """The multi-sine experiment around the pose q_c (n,) [rad or m] (module doc):
    t (K+1,) [s], q_d (K+1, n) joint references, amplitudes (n,), unit signals x (K+1, n) and the
    joints' frequencies [Hz]. ValueError for a band or duration that cannot excite every joint."""
    from hydrojax.hydraulics import no_load_speed

    K = int(round(duration / L))
    t, x, freqs = multisine(K, L, model.n, f_min=f_min, f_max=f_max, fade=1.0)
    q_c = np.asarray(q_c, float)
    amp = amplitudes(x, L, q_c, np.asarray(model.body.q_min), np.asarray(model.body.q_max),
                            np.asarray(no_load_speed(model.hyd)), range_fraction, speed_fraction)
    return t, q_c + amp * x, amp, x, freqs
