"""Test cases built from the library alone (no config, no command): the built-in arm, its
default gains and a circle of its [task] table."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from hydrojax.arm import default_arm, default_gains, default_task
from hydrojax.controllers import Gains
from hydrojax.rollout import RolloutConfig
from hydrojax.task import CircleTask, Reference, make_reference
from hydrojax.types import Model, PlantOptions


class Case(NamedTuple):
    model: Model
    gains: Gains
    task: CircleTask
    ref: Reference
    rcfg: RolloutConfig


def q_nominal():
    """(n,) the built-in arm's nominal posture (the start of the inverse kinematics)."""
    return jnp.asarray(default_task()["q_nominal"])


def circle_case(revolutions: float, speed: float = CircleTask.speed, ramp: float = CircleTask.ramp,
                plant: PlantOptions = PlantOptions()) -> Case:
    """The built-in arm with its default gains on a circle of its [task] centre: ``revolutions``
    turns at ``speed`` [deg/s] after a start-up ramp of ``ramp`` [s], the default loop choices
    with ``plant``."""
    model = default_arm()
    task = CircleTask(centre=tuple(default_task()["centre"]), speed=speed, ramp=ramp, revolutions=revolutions)
    rcfg = RolloutConfig(plant=plant)
    return Case(model, default_gains(model.n), task, make_reference(model, task, rcfg.L, q_nominal()), rcfg)
