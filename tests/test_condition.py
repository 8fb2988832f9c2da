"""A condition is one value type (veritas_core/steering/condition.py): parsed once where a person writes it,
read by its fields, rendered to its canonical text only for keys and tables."""

import re
from pathlib import Path

import pytest

from veritas_core.steering.condition import Condition, ConditionError

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("text", ["base", "steered", "veritas:n=16", "base:h=2", "first_sample:n=5,audit=true",
                                  "steered:model=learned/counterfactual-0123456789abcdef.pt",
                                  "counterfactual:model=m.pt,rule=argmax,audit=false", "vgps:model=v.pt,beta=0.0",
                                  "veritas:planner=oracle", "veritas:depth_aware=true,n=8"])  # fmt: skip
def test_the_canonical_text_is_the_text_that_keyed_stored_batches(text):
    assert str(Condition.parse(text)) == text  # batch ids, task names and result tables keep their keys
    assert Condition.parse(Condition.parse(text)) == Condition.parse(text)


def test_fields_are_read_by_name_not_by_substring():
    c = Condition.parse("counterfactual:model=m.pt,rule=argmax,n=16,h=2,audit=false,planner=oracle")
    assert (c.name, c.n, c.h, c.audit, c.planner) == ("counterfactual", 16, 2, False, "oracle")
    assert c.verifier_params == {"model": "m.pt", "rule": "argmax"}
    assert Condition.parse("steered").n is None and Condition.parse("base").is_plain
    built = Condition.of("first_sample", n=5, audit=True)
    assert str(built) == "first_sample:n=5,audit=true" and built == Condition.parse(str(built))
    assert str(built.with_options(n=8, planner="offline")) == "first_sample:n=8,audit=true,planner=offline"
    assert str(built.without("audit")) == "first_sample:n=5"


@pytest.mark.parametrize(("text", "why"), [
    ("veritas:n", "expected name"), ("base:n=4", "takes only h=H"), ("veritas:n=0", "n must be a whole number"),
    ("veritas:n=2,n=3", "given twice"), ("veritas:planner=gpt", "planner must be"), (":n=2", "expected name"),
    ("veritas:h=true", "h must be a whole number"),
])  # fmt: skip
def test_a_malformed_condition_is_refused_with_the_condition_named(text, why):
    with pytest.raises(ConditionError, match=why) as error:
        Condition.parse(text)
    assert repr(text.strip()) in str(error.value) or text in str(error.value)


def test_a_config_refuses_a_malformed_condition_naming_the_field():
    from veritas_core.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=r"experiments\.verifiers: condition 'veritas:n=zero'"):
        load_config(ROOT / "configs" / "quickstart.yaml", overrides=["experiments.verifiers=[base,'veritas:n=zero']"])


def test_no_code_builds_or_greps_a_condition_string_outside_the_type():
    """The grep the issue asks for: no f-string that starts a condition's text, no substring test on one."""
    building = re.compile(r'f"(base|steered|first_sample|veritas|foresight|counterfactual|vgps|robomonkey|random)'
                          r'(:[a-z_]+=|\{)|in str\(condition|"planner=oracle" in|",audit=')  # fmt: skip
    found = []
    for folder in ("veritas_core", "flows", "tasks"):
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "condition.py":
                continue
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if building.search(line):
                    found.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not found, found
