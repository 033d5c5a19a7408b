"""Tuning the gains: losses, gain parameterisation, solvers, Monte Carlo over uncertain plants,
identification of a plant from logs.

Modules:
    losses, objective, robust   the tracking loss, the default objective, the robust terms
    params                      gains <-> unconstrained parameters within bounds
    grad                        value and gradient of the objective (forward or reverse mode)
    solvers                     the optimisers (L-BFGS, Adam, ES, random search) and their driver
    plants, montecarlo          sampled plants and their vmapped evaluation
    identify, ident_stats, posterior, excite   identification from logs, its statistics, the
                                identified posterior, the designed experiment
    ident_model, ident_fit      identification's replay model and its least-squares machinery
    profile                     profile-likelihood intervals of the non-smooth identified parameters
    interrupt                   Ctrl-C and SIGTERM handling around long work
"""

__all__ = ["losses", "objective", "robust", "params", "grad", "solvers", "plants", "montecarlo", "identify", "ident_model", "ident_fit", "ident_stats", "profile", "posterior", "excite", "interrupt"]
