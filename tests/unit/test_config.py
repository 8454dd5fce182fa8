import math

import pytest

from pipeline.config import (
    Config,
    ConfigError,
    SimulationParams,
    WhipSpec,
    config_from_mapping,
    config_from_toml,
    config_to_mapping,
)


def test_whip_spec_defaults_are_table_1():
    spec = WhipSpec()
    assert (spec.length_m, spec.radius_m, spec.mass_kg) == (1.0, 0.005, 0.15)
    assert spec.youngs_modulus_pa == pytest.approx(0.0229e9)
    assert spec.gravity_m_s2 == pytest.approx(9.81)


def test_flexural_rigidity_matches_notes():
    # NOTES.md 2: I = pi r^4 / 4 = 4.909e-10 m^4 and E I = 0.01124 N m^2.
    spec = WhipSpec()
    assert spec.second_moment_m4 == pytest.approx(4.909e-10, rel=1e-3)
    assert spec.bending_stiffness_n_m2 == pytest.approx(0.01124, rel=1e-3)
    assert spec.loss_coefficient == pytest.approx(1.7467, rel=1e-3)


def test_toml_round_trip_sets_values():
    config = config_from_toml(
        '[whip]\nlength_m = 2\nmass_kg = 0.3\n[simulation]\ndamping = "off"\nrtol = 1e-9\n'
    )
    assert config.whip.length_m == 2.0 and isinstance(config.whip.length_m, float)
    assert config.whip.mass_kg == 0.3
    assert config.simulation == SimulationParams(damping="off", rtol=1e-9)
    assert config_from_mapping(config_to_mapping(config)) == config


def test_empty_document_gives_defaults():
    assert config_from_toml("") == Config()


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[whip]\nlenght_m = 1.0\n", "whip.lenght_m"),
        ("[whipp]\nlength_m = 1.0\n", "whipp"),
        ('[whip]\nlength_m = "long"\n', "whip.length_m"),
        ("[whip]\nradius_m = -0.1\n", "whip.radius_m"),
        ("[simulation]\nmax_num_steps = 1.5\n", "simulation.max_num_steps"),
        ('[simulation]\ndamping = "viscous"\n', "simulation.damping"),
        ("[simulation]\nrtol = true\n", "simulation.rtol"),
        ("whip = 3\n", "whip"),
    ],
)
def test_bad_keys_and_values_are_named(text, names):
    with pytest.raises(ConfigError) as caught:
        config_from_toml(text)
    assert str(caught.value).startswith(names)


def test_invalid_toml_is_a_config_error():
    with pytest.raises(ConfigError, match="not valid TOML"):
        config_from_toml("[whip\n")


def test_records_are_frozen():
    spec = WhipSpec()
    with pytest.raises(AttributeError):
        spec.length_m = 2.0  # type: ignore[misc]
    assert math.isclose(spec.length_m, 1.0)


def test_readme_documents_every_option_with_its_default():
    """The whip.toml in the README parses, and it is exactly the defaults: the docs cannot drift."""
    import re
    from pathlib import Path

    from pipeline.config import Config, config_from_toml, config_to_mapping

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    block = re.search(r"## Configuration \(`whip.toml`\).*?```toml\n(.*?)```", readme, re.S).group(1)
    documented = config_to_mapping(config_from_toml(block))
    assert documented == config_to_mapping(Config())

    def keys(mapping, prefix=""):
        for name, value in mapping.items():
            yield from keys(value, f"{prefix}{name}.") if isinstance(value, dict) else [f"{prefix}{name}"]

    for key in keys(config_to_mapping(Config())):
        assert re.search(rf"^{re.escape(key.split('.')[-1])} = ", block, re.M), f"{key} is not in the README"
