"""hydrojax: a differentiable simulator and gain-tuning toolkit for hydraulic manipulators."""

from hydrojax import dynamics
from hydrojax.arm import default_arm
from hydrojax.types import Hydraulics, Model, Nonlinearities, PlantOptions, PlantState, RigidBody
from hydrojax.io.urdf import URDFError, load_urdf

__all__ = [
    "dynamics",
    "load_urdf",
    "default_arm",
    "URDFError",
    "Model",
    "RigidBody",
    "Hydraulics",
    "Nonlinearities",
    "PlantOptions",
    "PlantState",
]
