"""The solvers' settings: ``OptConfig`` (the gradient methods, the [tuning] keys of the config)
and ``EsConfig`` (the gradient-free searches)."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, get_args

Method = Literal["lbfgs", "adam"]
Mode = Literal["rev", "fwd"]
Search = Literal["es", "random"]
METHODS = get_args(Method)
MODES = get_args(Mode)
SEARCHES = get_args(Search)


@dataclasses.dataclass(frozen=True)
class OptConfig:
    """method: 'lbfgs' | 'adam'; iterations: cap on accepted iterations; ftol, patience: relative
    loss decrease over the last ``patience`` iterations below which the run has converged; gtol:
    gradient ∞-norm in θ that counts as converged; max_step: largest |Δθ| of one step (∞-norm);
    memory: L-BFGS pairs kept; c1: Armijo constant; max_trials: line-search trials per iteration;
    lr, clip: Adam step and global-norm clip; checkpoint_every: iterations between checkpoints;
    mode: 'rev' | 'fwd' gradient."""

    method: Method = "lbfgs"
    iterations: int = 30
    ftol: float = 2e-3
    gtol: float = 1e-4
    patience: int = 3
    max_step: float = 1.0
    memory: int = 8
    c1: float = 1e-4
    max_trials: int = 8
    lr: float = 0.03
    clip: float = 1.0
    checkpoint_every: int = 1
    mode: Mode = "rev"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("iterations",):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0 (an integer), got {getattr(self, name)!r}")
        for name in ("patience", "memory", "max_trials", "checkpoint_every"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("ftol", "gtol"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("max_step", "lr", "clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.c1 < 0.5:
            raise ValueError(f"c1 must be in (0, 0.5), got {self.c1!r}")


@dataclasses.dataclass(frozen=True)
class EsConfig:
    """method: 'es' ((μ/μ_w, λ)-ES with CSA) | 'random' ((1+λ) random search); budget: rollouts
    at most, the start point's included; lam: λ, samples per generation; sigma: first step in θ;
    shrink: random search's factor on σ after a generation without improvement; seed: of the
    samples (numpy); target: stop once the best loss is at or below it."""

    method: Search = "es"
    budget: int = 120
    lam: int = 8
    sigma: float = 0.3
    shrink: float = 0.7
    seed: int = 0
    target: float = -math.inf

    def __post_init__(self):
        if self.method not in SEARCHES:
            raise ValueError(f"method must be one of {SEARCHES}, got {self.method!r}")
        for name in ("budget", "lam"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not self.sigma > 0:
            raise ValueError(f"sigma must be > 0, got {self.sigma!r}")
        if not 0 < self.shrink <= 1:
            raise ValueError(f"shrink must be in (0, 1], got {self.shrink!r}")


@dataclasses.dataclass(frozen=True)
class LMConfig:
    """Levenberg-Marquardt under ``minimise`` (``tuning.solvers.lm``): iterations: cap on
    linearisations (accepted steps); patience: accepted iterations in a row that each lowered the
    cost by less than the problem's threshold, after which the fit has stalled (FTOL); mu: the
    first damping; tries: damped steps solved per iteration before it reports no descent."""

    iterations: int = 40
    patience: int = 3
    mu: float = 1e-3
    tries: int = 12

    def __post_init__(self):
        for name, least in (("iterations", 0), ("patience", 1), ("tries", 1)):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= least):
                raise ValueError(f"{name} must be an integer >= {least}, got {getattr(self, name)!r}")
        if not self.mu >= 0:
            raise ValueError(f"mu must be >= 0, got {self.mu!r}")


__all__ = ["OptConfig", "EsConfig", "LMConfig", "METHODS", "MODES", "SEARCHES"]
