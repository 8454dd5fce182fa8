import re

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


def test_flexural_rigidity_matches_the_closed_form():
    # Tab. 1's r = 5 mm, E = 0.0229 GPa: I = pi r^4 / 4 = 4.909e-10 m^4 and E I = 0.01124 N m^2.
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
    spec = WhipSpec(length_m=2.0)
    with pytest.raises(AttributeError):
        spec.length_m = 3.0  # type: ignore[misc]
    assert spec.length_m == 2.0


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


# ---------------------------------------------------------------- every bound, at load time


def declared_options(record=None, section=""):
    """(section, key, metadata, annotation) of every option of the config, walking nested records."""
    import dataclasses
    import typing

    record = Config if record is None else record
    hints = typing.get_type_hints(record)
    for item in dataclasses.fields(record):
        key = f"{section}.{item.name}" if section else item.name
        if dataclasses.is_dataclass(hints[item.name]):
            yield from declared_options(hints[item.name], key)
        elif section:
            yield section, item.name, item.metadata, hints[item.name]


OPTIONS = [option for option in declared_options() if option[2]]
OPTION_IDS = [f"{section}.{name}" for section, name, _, _ in OPTIONS]


def nested(section: str, name: str, value) -> dict:
    """{"track": {"segment": {name: value}}} for section "track.segment"."""
    mapping: dict = {name: value}
    for part in reversed(section.split(".")):
        mapping = {part: mapping}
    return mapping


def bad_value(draw, metadata, annotation):
    """A value of the right type that breaks one of the option's declared bounds."""
    from hypothesis import strategies as st

    from pipeline.options import choices_of

    choices = choices_of(metadata)
    if choices:
        return draw(st.text(min_size=1, max_size=12).filter(lambda text: text not in choices))
    integer = "int" in str(annotation)
    low, high = metadata["low"], metadata["high"]
    sides = [s for s, bound in (("low", low), ("high", high)) if bound is not None]
    side = draw(st.sampled_from(sides))
    if integer:
        value = (
            int(low) - draw(st.integers(1, 10**6))
            if side == "low"
            else int(high) + draw(st.integers(1, 10**6))
        )
        if side == "low" and metadata["low_open"]:
            value = int(low) - draw(st.integers(0, 10**6))
    else:
        delta = draw(st.floats(1e-6, 1e12) | st.just(float("inf")))
        if side == "low":
            value = low if metadata["low_open"] and draw(st.booleans()) else low - delta * max(1.0, abs(low))
        else:
            value = (
                high if metadata["high_open"] and draw(st.booleans()) else high + delta * max(1.0, abs(high))
            )
    if "tuple" in str(annotation):
        length = 2 if "..." not in str(annotation) and "float, float" in str(annotation) else 3
        return [value] * length if length == 2 else [value]
    return value


@pytest.mark.parametrize(("section", "name", "metadata", "annotation"), OPTIONS, ids=OPTION_IDS)
def test_every_bound_is_checked_at_load_and_names_the_key(section, name, metadata, annotation):
    from hypothesis import given, settings
    from hypothesis import strategies as st

    @given(st.data())
    @settings(max_examples=15)
    def check(data):
        value = bad_value(data.draw, metadata, annotation)
        with pytest.raises(ConfigError) as caught:
            config_from_mapping(nested(section, name, value))
        message = str(caught.value)
        assert message.startswith(f"{section}.{name}: expected") and "\n" not in message, message

    check()


@pytest.mark.parametrize(("section", "name", "metadata", "annotation"), OPTIONS, ids=OPTION_IDS)
def test_a_value_of_the_wrong_type_names_the_key(section, name, metadata, annotation):
    wrong = [1.5] if "str" in str(annotation) else "ten"
    with pytest.raises(ConfigError, match=rf"^{re.escape(section)}\.{name}: expected"):
        config_from_mapping(nested(section, name, wrong))


@pytest.mark.parametrize(
    ("text", "key", "fragment"),
    [
        ("[fit]\nlower_log10 = 3.0\nupper_log10 = 1.0\n", "fit.lower_log10", "less than fit.upper_log10"),
        ("[fit]\ngrid_log10 = [-9.0, 0.0]\n", "fit.grid_log10", "within [fit.lower_log10"),
        ("[fit]\ngrid_log10 = [1.0, 0.0]\n", "fit.grid_log10", "increasing"),
        ("[fit]\norders = [4, 4]\n", "fit.orders", "distinct"),
        ("[fit]\norders = []\n", "fit.orders", "at least one"),
        (
            "[track.stations]\nlength_tolerance = [1.02, 0.97]\n",
            "track.stations.length_tolerance",
            "increasing",
        ),
        (
            "[track.stations]\nlength_tolerance = [1.01, 1.05]\n",
            "track.stations.length_tolerance",
            "low <= 1",
        ),
        ("[track.segment]\nlow_factor = 9.0\nhigh_factor = 3.0\n", "track.segment.high_factor", "low_factor"),
        ("[track.skeleton]\nsample_step_px = -2.0\n", "track.skeleton.sample_step_px", "> 0"),
        (
            '[simulation]\ndamping = "viscous"\n',
            "simulation.damping",
            "'eq12', 'consistent', 'kelvin-voigt', 'off'",
        ),
        ("[whip]\nradius_m = 0.6\n", "whip.radius_m", "half the length"),
    ],
)
def test_bounds_across_options_are_checked_at_load(text, key, fragment):
    with pytest.raises(ConfigError) as caught:
        config_from_toml(text)
    assert str(caught.value).startswith(key) and fragment in str(caught.value)


def test_execution_is_not_part_of_the_results_key():
    from pipeline.config import ExecutionParams

    assert Config(execution=ExecutionParams(workers=1)).results_key_parts() == Config().results_key_parts()
    assert "execution" not in Config().results_key_parts()
