"""The declarative task schema: one validator for every field, and the docs tables come from it."""

import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from avi_orch.baselines.hiro import HIROConfig
from avi_orch.baselines.spectrl import SpectRLConfig
from avi_orch.config import ConfigError, build, docs_table
from avi_orch.families.ant import AntEnvConfig
from avi_orch.families.rooms import RoomsEnvConfig
from avi_orch.learners.ars import ARSConfig
from avi_orch.learners.td3 import TD3Config
from avi_orch.task import AVIConfig, EvalConfig, RAVIConfig

from .conftest import ROOT

SCHEMAS = [(ARSConfig, "learner."), (TD3Config, "learner."), (SpectRLConfig, "learner."), (HIROConfig, "learner."),
           (AVIConfig, "avi."), (RAVIConfig, "ravi."), (EvalConfig, "evaluation."), (AntEnvConfig, "env."),
           (RoomsEnvConfig, "env.")]


@pytest.mark.parametrize(("value", "message"), [
    (float("nan"), "must be a finite number"), (float("inf"), "must be a finite number"),
    ("0.1", "must be a number"), (True, "must be a number"), ([0.1], "must be a number"), (0.0, "must be positive"),
])
def test_bad_float_values_name_the_field(value, message):
    with pytest.raises(ConfigError, match=rf"^learner\.noise: {message}"):
        build(ARSConfig, {"noise": value}, "learner.")


@pytest.mark.parametrize(("value", "message"), [
    (2.5, "must be a whole number"), (2**64, "too large"), ("7", "must be a whole number"), (0, "must be positive"),
])
def test_bad_int_values_name_the_field(value, message):
    with pytest.raises(ConfigError, match=rf"^learner\.iterations: .*{message}"):
        build(ARSConfig, {"iterations": value}, "learner.")


def test_lists_choices_tables_and_cross_field_rules():
    with pytest.raises(ConfigError, match=r"^learner\.hidden: must be 2 whole numbers"):
        build(TD3Config, {"hidden": [32]}, "learner.")
    with pytest.raises(ConfigError, match=r"^learner\.hidden\[1\]: must be positive"):
        build(ARSConfig, {"hidden": [30, -1]}, "learner.")
    with pytest.raises(ConfigError, match=r'^learner\.normalization: unknown value .* choose one of "per-dimension"'):
        build(ARSConfig, {"normalization": "z-score"}, "learner.")
    with pytest.raises(ConfigError, match=r"^avi: must be a table"):
        build(AVIConfig, 3, "avi.")
    with pytest.raises(ConfigError, match=r"^learner\.top: must not exceed learner\.directions"):
        build(ARSConfig, {"top": 40}, "learner.")
    with pytest.raises(ConfigError, match=r"^env\.gamma: must be > 0 and < 1"):
        build(RoomsEnvConfig, {"gamma": 1.0}, "env.")
    assert build(ARSConfig, {"noise": 1}, "learner.").noise == 1  # as written: values are part of identities


@given(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=5),
                 st.lists(st.integers(), max_size=3), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2)))
def test_any_value_in_any_field_is_accepted_only_when_valid(value):
    for cls, prefix in SCHEMAS:
        for name in cls.__dataclass_fields__:
            try:
                obj = build(cls, {name: value}, prefix)
            except ConfigError as exc:
                assert f"{prefix}{name}" in str(exc) and "\n" not in str(exc)  # a cross-field rule names both
                continue
            got = getattr(obj, name)
            assert not (isinstance(got, float) and not math.isfinite(got))
            assert type(got) is type(cls.__dataclass_fields__[name].default) or isinstance(got, int)


def test_docs_tables_come_from_the_schema():
    tasks = Path(ROOT / "docs" / "TASKS.md").read_text()
    for cls, prefix in SCHEMAS:
        assert docs_table(cls, prefix) in tasks, f"docs/TASKS.md lacks the generated table of {cls.__name__}"


def test_an_unknown_key_with_odd_characters_is_still_one_line():
    with pytest.raises(ConfigError) as err:
        build(ARSConfig, {"a\nb": 1}, "learner.")
    assert "\n" not in str(err.value) and str(err.value).startswith("learner.'a\\nb': unknown key")
