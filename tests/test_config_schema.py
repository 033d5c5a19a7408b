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
