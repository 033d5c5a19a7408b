"""Losses, gain parameterisation, optax loops and Monte Carlo over uncertain plants."""
