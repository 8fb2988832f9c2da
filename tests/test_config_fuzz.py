"""Config fuzzing (hypothesis over the schema): a config file with one value changed to anything YAML can say,
or one key added anywhere, is either rejected with a ConfigError that names the file and the dotted key, or
accepted and then usable by what runs first (hashing, round-tripping, steering settings, the planner, the corpus).
Nothing accepted may crash later; nothing rejected may leave the user guessing which key was wrong."""

from __future__ import annotations

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flows.campaigns.fuzz import (
    _value_at,
    config_leaves,
    config_sections,
    fuzz_bases,
    fuzz_configs,
    set_at,
    try_config,
    yaml_values,
)
from veritas_core.config import ConfigError, load_config

BASE, WITH_CORPUS = fuzz_bases()


def check(tmp_path, raw: dict, changed: tuple[str, ...]) -> None:
    """Rejected naming the key, or accepted and usable: flows.campaigns.fuzz.try_config raises FuzzCrash otherwise."""
    assert try_config(tmp_path / "fuzz.yaml", raw, changed) in ("rejected", "accepted")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(base=st.sampled_from([BASE, WITH_CORPUS]), data=st.data())
def test_a_changed_value_is_rejected_by_name_or_works(tmp_path, base, data):
    changed = data.draw(st.sampled_from(config_leaves(base)))
    value = data.draw(yaml_values())
    check(tmp_path, set_at(base, changed, value), changed)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_an_added_key_anywhere_is_rejected_by_its_dotted_name(tmp_path, data):
    where = data.draw(st.sampled_from(config_sections(WITH_CORPUS)))
    key = data.draw(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=3, max_size=10))
    parent = WITH_CORPUS
    for part in where:
        parent = parent[part]
    if key in parent:
        return
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(set_at(WITH_CORPUS, (*where, key), 1)))
    # verifier.params is the verifier's own keyword arguments: checked against the registered class
    expected = (
        f"has no parameter '{key}'" if where == ("verifier", "params") else f"unknown key '{'.'.join((*where, key))}'"
    )
    with pytest.raises(ConfigError, match=expected):
        load_config(path)


FLOAT_LEAVES = [path for path in config_leaves(WITH_CORPUS) if isinstance(_value_at(WITH_CORPUS, path), float)]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("changed", FLOAT_LEAVES, ids=".".join)
def test_no_float_setting_takes_nan_or_infinity(tmp_path, changed, bad):
    """YAML spells them .nan and .inf; a learning rate or a weight that is not a number must never be accepted."""
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(set_at(WITH_CORPUS, changed, bad)))
    with pytest.raises(ConfigError, match=".".join(changed)):
        load_config(path)


def test_the_fuzz_campaign_counts_every_config_and_finds_no_crash(tmp_path):
    """`veritas reliability fuzz`'s counts: every config tried is rejected by name, accepted, or a crash."""
    summary = fuzz_configs(tmp_path, examples=40, seed=1)
    assert summary["configs_tried"] > 20 and summary["crashes"] == 0, summary["crash_examples"]
    assert summary["rejected_by_name"] + summary["accepted_and_usable"] == summary["configs_tried"]
    assert summary["rejected_by_name"] > 0 and summary["accepted_and_usable"] > 0
