"""Config fuzzing (hypothesis over the schema): a config file with one value changed to anything YAML can say,
or one key added anywhere, is either rejected with a ConfigError that names the file and the dotted key, or
accepted and then usable by what runs first (hashing, round-tripping, steering settings, the planner, the corpus).
Nothing accepted may crash later; nothing rejected may leave the user guessing which key was wrong."""

from __future__ import annotations

import math

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from veritas_core.config import ConfigError, ExperimentConfig, config_hash, load_config

BASE = ExperimentConfig.model_validate({"name": "fuzz"}).model_dump(mode="json")
# A representative of each profile's nested sections: the corpus and the planner have their own validators.
WITH_CORPUS = {**BASE, "pretrain": {**BASE["pretrain"], "corpus": {"pairs": "all"}}}


def leaves(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out += leaves(value, (*prefix, key))
        else:
            out.append((*prefix, key))
    return out


def sections(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for key, value in tree.items():
        if isinstance(value, dict):
            out += sections(value, (*prefix, key))
    return out


yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**12), 10**12) | st.text(max_size=12)
    | st.floats(allow_nan=True, allow_infinity=True),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(min_size=1, max_size=6), inner, max_size=3),
    max_leaves=5,
)  # fmt: skip


def _value_at(tree: dict, path: tuple[str, ...]):
    for part in path:
        tree = tree[part]
    return tree


def set_at(tree: dict, path: tuple[str, ...], value) -> dict:
    copy = dict(tree)
    if len(path) == 1:
        copy[path[0]] = value
    else:
        copy[path[0]] = set_at(dict(copy.get(path[0]) or {}), path[1:], value)
    return copy


def used_first(config: ExperimentConfig) -> None:
    """What every run does with a config before any episode: each must work on an accepted config."""
    from veritas_core.planning.planners import make_planner
    from veritas_core.steering.conditions import steer_settings

    assert ExperimentConfig.model_validate(config.model_dump(mode="json")) == config  # round-trips
    config_hash(config)
    steer_settings(config, "checkpoint", "steered", None, {})
    steer_settings(config, "checkpoint", "base", None, {})
    make_planner(config.planner)  # an endpoint is only called when a plan is asked for
    if config.pretrain.corpus is not None:
        assert sum(config.pretrain.corpus.demo_counts(config.sim.tasks).values()) > 0
    for value in (config.finetune.lr, config.verifier.alpha, config.pretrain.lr):
        assert math.isfinite(value)


def check(tmp_path, raw: dict, changed: tuple[str, ...]) -> None:
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(raw, allow_unicode=True))
    try:
        config = load_config(path)
    except ConfigError as err:
        message = str(err)
        assert str(path) in message
        # the changed key, or the section whose cross-field rule it broke, is named
        assert any(".".join(changed[:depth]) in message for depth in range(len(changed), 0, -1)), message
        return
    used_first(config)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(base=st.sampled_from([BASE, WITH_CORPUS]), data=st.data())
def test_a_changed_value_is_rejected_by_name_or_works(tmp_path, base, data):
    changed = data.draw(st.sampled_from(leaves(base)))
    value = data.draw(yaml_values)
    check(tmp_path, set_at(base, changed, value), changed)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_an_added_key_anywhere_is_rejected_by_its_dotted_name(tmp_path, data):
    where = data.draw(st.sampled_from(sections(WITH_CORPUS)))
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


FLOAT_LEAVES = [path for path in leaves(WITH_CORPUS) if isinstance(_value_at(WITH_CORPUS, path), float)]


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), float("-inf")], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("changed", FLOAT_LEAVES, ids=".".join)
def test_no_float_setting_takes_nan_or_infinity(tmp_path, changed, bad):
    """YAML spells them .nan and .inf; a learning rate or a weight that is not a number must never be accepted."""
    path = tmp_path / "fuzz.yaml"
    path.write_text(yaml.safe_dump(set_at(WITH_CORPUS, changed, bad)))
    with pytest.raises(ConfigError, match=".".join(changed)):
        load_config(path)
