"""Fuzzed configs, counted for the reliability page: `fuzz_configs(examples)` runs hypothesis over the config
schema; every config is rejected naming its dotted key or accepted and usable by what runs first. A crash is
anything else."""

from __future__ import annotations

import math
import time
from collections import Counter
from pathlib import Path

from veritas_core.config import ConfigError, ExperimentConfig, config_hash, load_config
from veritas_core.planning.planners import make_planner
from veritas_core.steering.conditions import steer_settings


class FuzzCrash(Exception):
    """A fuzzed config that crashed, or was rejected without naming its key."""


def config_leaves(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out += config_leaves(value, (*prefix, key))
        else:
            out.append((*prefix, key))
    return out


def config_sections(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for key, value in tree.items():
        if isinstance(value, dict):
            out += config_sections(value, (*prefix, key))
    return out


def set_at(tree: dict, path: tuple[str, ...], value) -> dict:
    copy = dict(tree)
    if len(path) == 1:
        copy[path[0]] = value
    else:
        copy[path[0]] = set_at(dict(copy.get(path[0]) or {}), path[1:], value)
    return copy


def fuzz_bases() -> list[dict]:
    """The schema's defaults, with and without a pretraining corpus (which has validators of its own)."""
    base = ExperimentConfig.model_validate({"name": "fuzz"}).model_dump(mode="json")
    return [base, {**base, "pretrain": {**base["pretrain"], "corpus": {"pairs": "all"}}}]


def yaml_values():
    """Anything YAML can say, nested a little."""
    from hypothesis import strategies as st

    scalars = (st.none() | st.booleans() | st.integers(-(10**12), 10**12) | st.text(max_size=12)
               | st.floats(allow_nan=True, allow_infinity=True))  # fmt: skip

    def nested(inner):
        return st.lists(inner, max_size=3) | st.dictionaries(st.text(min_size=1, max_size=6), inner, max_size=3)

    return st.recursive(scalars, nested, max_leaves=5)


def like(default):
    """Values of `default`'s own type, around it."""
    from hypothesis import strategies as st

    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(-2, max(4, 4 * default))
    if isinstance(default, float):
        return st.floats(-1.0, max(2.0, 4 * default), allow_nan=False)
    if isinstance(default, str):
        return st.sampled_from([default, "", default.upper(), default + "x"])
    if isinstance(default, list):
        return st.lists(st.sampled_from(default), max_size=len(default) + 1) if default else st.just([])
    return yaml_values()


def _value_at(tree: dict, path: tuple[str, ...]):
    for part in path:
        tree = tree[part]
    return tree


def used_first(config) -> None:
    """What every run does with a config before any episode: each must work on an accepted config."""
    if ExperimentConfig.model_validate(config.model_dump(mode="json")) != config:
        raise FuzzCrash("the accepted config does not round-trip")
    config_hash(config)
    steer_settings(config, "checkpoint", "steered", None, {})
    steer_settings(config, "checkpoint", "base", None, {})
    make_planner(config.planner)  # an endpoint is only called when a plan is asked for
    if config.pretrain.corpus is not None and sum(config.pretrain.corpus.demo_counts(config.sim.tasks).values()) == 0:
        raise FuzzCrash("an accepted corpus selects no demonstration")
    for value in (config.finetune.lr, config.verifier.alpha, config.pretrain.lr):
        if not math.isfinite(value):
            raise FuzzCrash(f"an accepted config has a non-finite setting ({value})")


def try_config(path: Path, raw: dict, changed: tuple[str, ...]) -> str:
    """ "rejected" (a ConfigError naming the file and the changed key or its section) or "accepted" (and usable);
    raises FuzzCrash otherwise."""
    import yaml

    path.write_text(yaml.safe_dump(raw, allow_unicode=True))
    try:
        config = load_config(path)
    except ConfigError as err:
        message = str(err)
        named = any(".".join(changed[:depth]) in message for depth in range(len(changed), 0, -1))
        if str(path) not in message or not named:
            raise FuzzCrash(f"rejected without naming {'.'.join(changed)}: {message[:200]}") from err
        return "rejected"
    except Exception as exc:  # anything but a ConfigError is a crash
        raise FuzzCrash(f"{type(exc).__name__} while loading: {str(exc)[:200]}") from exc
    try:
        used_first(config)
    except FuzzCrash:
        raise
    except Exception as exc:  # accepted, then crashed on first use
        raise FuzzCrash(f"accepted, then {type(exc).__name__} on first use: {str(exc)[:200]}") from exc
    return "accepted"


def fuzz_configs(workdir: Path, *, examples: int = 1000, seed: int = 0) -> dict:
    """`examples` fuzzed configs (one in four adds a key; the rest change one value: to anything YAML can say,
    or to a value of the default's type), counted by outcome."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hypothesis_seed
    from hypothesis import strategies as st

    path = Path(workdir) / "fuzz.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: Counter = Counter()
    crashes: list[dict] = []
    bases = fuzz_bases()

    def record(raw: dict, changed: tuple[str, ...], value) -> None:
        try:
            counts[try_config(path, raw, changed)] += 1
        except FuzzCrash as exc:
            counts["crash"] += 1
            if len(crashes) < 10:
                crashes.append({"key": ".".join(changed), "value": repr(value)[:80], "error": str(exc)})

    @hypothesis_seed(seed)
    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def run(data) -> None:
        base = data.draw(st.sampled_from(bases))
        kind = data.draw(st.integers(0, 3))
        if kind > 0:
            changed = data.draw(st.sampled_from(config_leaves(base)))
            # half of them anything YAML can say, half a value of the default's own type (mostly accepted: the
            # cases where a config that loads could still crash later)
            value = data.draw(yaml_values() if kind == 1 else like(_value_at(base, changed)))
            record(set_at(base, changed, value), changed, value)
            return
        where = data.draw(st.sampled_from(config_sections(base)))
        parent = base
        for part in where:
            parent = parent[part]
        key = data.draw(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=3, max_size=10))
        if key not in parent:
            record(set_at(base, (*where, key), 1), (*where, key), 1)

    started = time.perf_counter()
    run()
    tried = sum(counts.values())
    return {"seed": seed, "examples": examples, "configs_tried": tried, "rejected_by_name": counts["rejected"],
            "accepted_and_usable": counts["accepted"], "crashes": counts["crash"], "crash_examples": crashes,
            "seconds": round(time.perf_counter() - started, 1)}  # fmt: skip
