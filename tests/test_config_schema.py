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


def test_config_show_prints_toml_that_loads_back_to_the_same_config(tmp_path, capsys):
    """``hydrojax config show`` for the defaults and for every shipped config: its TOML, written to a
    file and loaded as a config, is the same effective config (every key, type and value)."""
    import tomllib
    from pathlib import Path

    from experiments import cli

    shipped = sorted(Path(config.__file__).parent.joinpath("configs").glob("*.toml"))
    assert shipped, "no shipped configs found"
    for src in [None, *shipped]:
        want = config.load(src)
        assert cli.main(["config", "show"] + ([] if src is None else ["--config", str(src)])) == 0
        text = capsys.readouterr().out
        assert tomllib.loads(text) == want, src
        f = tmp_path / "shown.toml"
        f.write_text(text)
        assert config.load(f) == want, src


def test_config_show_bad_file_is_a_usage_error(tmp_path, capsys):
    from experiments import cli

    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nsubsteps = 0\n")
    assert cli.main(["config", "show", "--config", str(bad)]) == 2
    assert "plant.substeps" in capsys.readouterr().err
