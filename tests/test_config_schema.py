"""The config's schema is the library's dataclasses: every key of a dataclass section has that
class's default, the default config builds each class's default object, and a bad value in any
section is a ConfigError that names the section and the key."""

import dataclasses

import numpy as np
import pytest

from experiments.runtime import config
from hydrojax.types import PlantOptions
from tuning.solvers import OptConfig


def test_every_dataclass_key_defaults_to_its_field_default():
    d = config.defaults()
    sections = config.sections()
    assert set(sections) >= {"plant", "controller", "task", "tuning", "tuning.weights", "tuning.robust",
                             "montecarlo"}
    for dotted, (cls, keys) in sections.items():
        table = d
        for part in dotted.split("."):
            table = table[part]
        fields = (({f.name: f.default for f in dataclasses.fields(cls)}) if dataclasses.is_dataclass(cls)
                  else cls._field_defaults)
        for key, name in keys.items():
            want = fields[name]
            want = [list(x) if isinstance(x, tuple) else x for x in want] if isinstance(want, tuple) else want
            assert table[key] == want and type(table[key]) is type(want), (dotted, key, table[key], want)
    assert config.DEFAULTS["plant"] == dataclasses.asdict(PlantOptions())


def test_the_default_config_builds_each_default_object():
    from hydrojax.rollout import RolloutConfig
    from tuning.losses import LossWeights
    from tuning.montecarlo import StudyConfig
    from tuning.robust import RobustConfig

    cfg = config.load()
    assert config.make(cfg, "tuning") == OptConfig()
    assert config.make(cfg, "plant") == PlantOptions()
    assert config.make(cfg, "controller") == RolloutConfig()
    assert config.make(cfg, "tuning.robust") == RobustConfig()
    assert config.make(cfg, "montecarlo") == StudyConfig()
    w, w0 = config.make(cfg, "tuning.weights"), LossWeights().checked()
    for name in LossWeights._fields:
        np.testing.assert_array_equal(np.asarray(getattr(w, name)), np.asarray(getattr(w0, name)), err_msg=name)


@pytest.mark.parametrize("dotted, key, value", [
    ("plant", "substeps", 0), ("plant", "integrator", "euler"), ("controller", "L", -1e-3),
    ("controller", "kind", "lqr"), ("task", "radius", -0.3), ("task", "plane", [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
    ("tuning", "lr", 0.0), ("tuning", "method", "bfgs"), ("tuning.weights", "sat_frac", 2.0),
    ("tuning.weights", "rms", [1.0, 2.0]), ("tuning.robust", "alpha", 0.0), ("tuning.robust", "risk", "worst"),
    ("montecarlo", "chunk", 0), ("montecarlo", "dtype", "float16"), ("arm", "payload", -5.0), ("tuning", "bound_factor", 1.0),
    ("tuning", "horizon", "half"), ("tuning.heldout", "plants", -1), ("task", "centre", [1.0, 2.0]),
])
def test_a_bad_value_in_every_section_names_section_and_key(dotted, key, value):
    over = {key: value}
    for part in reversed(dotted.split(".")):
        over = {part: over}
    name = f"{dotted}.{key}" if dotted != "tuning.heldout" else "tuning.heldout"
    with pytest.raises(config.ConfigError, match=r"^" + name.replace(".", r"\.") + r"\b"):
        config.load(overrides=over)


def test_robust_defaults_are_the_library_defaults():
    """The margin hinge checks the certificate's own operating points, and the risk's temperature
    and the hinge's width are RobustSpec's defaults."""
    from hydrojax.analysis.stability import DEFAULT_POINTS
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

    from experiments.commands import cli

    shipped = sorted(Path(config.__file__).parents[1].joinpath("configs").glob("*.toml"))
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
    from experiments.commands import cli

    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nsubsteps = 0\n")
    assert cli.main(["config", "show", "--config", str(bad)]) == 2
    assert "plant.substeps" in capsys.readouterr().err
