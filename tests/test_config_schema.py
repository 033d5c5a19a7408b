"""The config's defaults are the library's: every [plant] key equals its PlantOptions default,
and the optimiser keys of [tuning] equal OptConfig's."""

import dataclasses

from experiments import config
from hydrojax.types import PlantOptions
from tuning.optimise import OptConfig


def test_plant_section_defaults_are_plant_options_defaults():
    assert config.DEFAULTS["plant"] == dataclasses.asdict(PlantOptions())


def test_tuning_optimiser_defaults_are_opt_config_defaults():
    from experiments.tune import opt_config

    assert opt_config(config.load()["tuning"]) == OptConfig()


def test_robust_defaults_are_the_library_defaults():
    """The margin hinge checks the certificate's own operating points, and the risk's temperature
    and the hinge's width are RobustSpec's defaults."""
    from hydrojax.stability import DEFAULT_POINTS
    from tuning.robust import RobustSpec

    r = config.DEFAULTS["tuning"]["robust"]
    assert r["margin_points"] == DEFAULT_POINTS
    assert r["temperature"] == RobustSpec._field_defaults["temperature"]
    assert r["margin_width"] == RobustSpec._field_defaults["margin_width"]
