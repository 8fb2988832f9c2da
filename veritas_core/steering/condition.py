"""A condition as a value: which verifier steers a batch and how, with named fields.

A person writes a condition as `name[:key=value,...]` ("base", "steered", "veritas:n=16",
"first_sample:n=5,audit=true", "steered:model=learned/counterfactual-<id>.pt"): in a config
(`experiments.verifiers`), on the command line, or in a flow that builds one. It is parsed once, there, into a
`Condition`; code reads its fields (`n`, `h`, `audit`, `planner`, `verifier_params`), never the text. `str()`
renders the canonical text, used only for keys (task parameters, batch ids, result tables) and labels; it keeps
the options in the order written, so that the conditions that keyed stored batches and cached tasks before this
type existed render to the same strings.

This module imports nothing of the library: the config validates conditions with it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import yaml

# The options steering reads itself; every other option is a parameter of the verifier.
STEERING_OPTIONS = ("n", "h", "audit", "planner")
PLANNERS = ("offline", "openai", "oracle")


class ConditionError(ValueError):
    """A condition that cannot be parsed or does not make sense, with the condition in its message."""


def _render(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    return str(value)


@dataclass(frozen=True)
class Condition:
    """`name` is "base" (the plain policy), "steered" (the config's steering) or a registered verifier;
    `options` are (key, value) pairs in the order written."""

    name: str
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in ":,= "):
            raise ConditionError(f"condition {str(self)!r}: expected name[:key=value,...]")
        keys = [k for k, _ in self.options]
        if len(keys) != len(set(keys)):
            raise ConditionError(f"condition {str(self)!r}: an option is given twice")
        if self.name == "base" and set(keys) - {"h"}:
            raise ConditionError(f"condition {str(self)!r}: the plain policy takes only h=H")
        if self.planner is not None and self.planner not in PLANNERS:
            raise ConditionError(f"condition {str(self)!r}: planner must be {', '.join(PLANNERS)}, "
                                 f"got {self.planner!r}")  # fmt: skip
        for key in ("n", "h"):
            value = self.get(key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConditionError(f"condition {str(self)!r}: {key} must be a whole number >= 1, got {value!r}")

    @classmethod
    def parse(cls, text: str | Condition) -> Condition:
        """`name[:key=value,...]` -> a Condition (values read as YAML scalars: 16, true, 0.5, a path)."""
        if isinstance(text, Condition):
            return text
        if not isinstance(text, str):
            raise ConditionError(f"condition {text!r}: expected a string name[:key=value,...]")
        name, _, raw = text.strip().partition(":")
        options = []
        for part in (p for p in raw.split(",") if p.strip()):
            key, sep, value = part.partition("=")
            if not sep or not key.strip():
                raise ConditionError(f"condition {text!r}: expected name[:key=value,...]")
            try:
                options.append((key.strip(), yaml.safe_load(value.strip())))
            except yaml.YAMLError:
                raise ConditionError(f"condition {text!r}: {key.strip()}={value.strip()} is not a value") from None
        return cls(name.strip(), tuple(options))

    @classmethod
    def of(cls, name: str, **options: Any) -> Condition:
        """A condition built in code, its options in keyword order: `Condition.of("first_sample", n=5, audit=True)`."""
        return cls(name, tuple(options.items()))

    def with_options(self, **options: Any) -> Condition:
        """The same condition with `options` set (a new key goes last, an existing one keeps its place)."""
        kept = tuple((k, options.pop(k) if k in options else v) for k, v in self.options)
        return Condition(self.name, kept + tuple(options.items()))

    def without(self, *keys: str) -> Condition:
        return Condition(self.name, tuple((k, v) for k, v in self.options if k not in keys))

    def get(self, key: str, default: Any = None) -> Any:
        return dict(self.options).get(key, default)

    @property
    def is_plain(self) -> bool:
        return self.name == "base"

    @property
    def n(self) -> int | None:
        return self.get("n")

    @property
    def h(self) -> int | None:
        return self.get("h")

    @property
    def audit(self) -> bool | None:
        value = self.get("audit")
        return None if value is None else bool(value)

    @property
    def planner(self) -> str | None:
        return self.get("planner")

    @property
    def verifier_params(self) -> dict[str, Any]:
        """The options that are the verifier's parameters (every option steering does not read itself)."""
        return {k: v for k, v in self.options if k not in STEERING_OPTIONS}

    def __str__(self) -> str:
        if not self.options:
            return self.name
        return f"{self.name}:" + ",".join(f"{k}={_render(v)}" for k, v in self.options)
