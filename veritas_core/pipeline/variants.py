"""Experiment variants: a named experiment on a profile with its overrides, instead of `--set` strings copied
from a summary.

A variant is an entry in a YAML file under `configs/variants/` (every file there is read; names are unique
across them): which experiment (`veritas experiment run NAME`), which profile, the overrides in the order they
apply, a description, and the committed summary it produced, if any. `configs/variants/published.yaml` holds the
variants behind the summaries under `results/`, each written as that summary's command recorded it. A profile
can move after a summary was written (a new key, another default), so a variant says whether its config today is
still the one the summary recorded (`config_hash`), and a person can tell a rerun from a reproduction.
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from veritas_core.config import ConfigError, ExperimentConfig, config_hash, load_config

REPO = Path(__file__).resolve().parents[2]
VARIANTS_DIR = REPO / "configs" / "variants"
# the paper's experiments, as flows/experiments.py registers them (repeated here: the library never imports flows)
EXPERIMENTS = ("verifiers", "n-sweep", "horizon-sweep", "rounds", "data-scaling", "finetune-recipes")


class VariantError(ValueError):
    """A variant that does not exist or cannot be used; the message names the file and the field."""


class Variant(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    experiment: str = Field(description="one of the paper's experiments: " + ", ".join(EXPERIMENTS))
    config: str = Field(description="the profile, relative to the repository (configs/...yaml)")
    overrides: list[str] = Field([], alias="set", description="--set overrides, in the order they apply")
    description: str | None = None
    result: str | None = Field(None, description="the committed summary this variant produced (results/...json)")
    source: str = Field("", description="the file the variant is written in")

    def load(self) -> ExperimentConfig:
        """The experiment config this variant runs (the profile with the overrides applied, validated)."""
        return load_config(REPO / self.config, self.overrides)

    def command(self, extra: list[str] = ()) -> str:
        """The `veritas experiment run` command line this variant stands for (plus `extra` overrides)."""
        overrides = [*self.overrides, *extra]
        return " ".join(["veritas experiment run", self.experiment, "-c", shlex.quote(self.config),
                         *(f"--set {shlex.quote(o)}" for o in overrides)])  # fmt: skip

    def recorded(self) -> dict | None:
        """What its committed summary recorded (command, config hash), when it names one."""
        if not self.result:
            return None
        summary = json.loads((REPO / self.result).read_text())
        return {"command": summary.get("command"), "config_hash": summary.get("config_hash")}

    def matches_record(self) -> bool | None:
        """Is today's config the one its summary recorded? None when there is no summary to compare with."""
        recorded = self.recorded()
        if recorded is None or not recorded["config_hash"]:
            return None
        return config_hash(self.load()) == recorded["config_hash"]


def load_variants(directory: Path = VARIANTS_DIR) -> dict[str, Variant]:
    """Every variant written under `directory`, by name; a VariantError names the file and the field."""
    variants: dict[str, Variant] = {}
    for path in sorted(Path(directory).glob("*.yaml")):
        try:
            entries = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise VariantError(f"{path}: not YAML ({exc})") from None
        if not isinstance(entries, dict):
            raise VariantError(f"{path}: expected a mapping of variant names to entries")
        for name, entry in entries.items():
            if name in variants:
                raise VariantError(f"{path}: variant {name!r} is also written in {variants[name].source}")
            try:
                variant = Variant.model_validate({**(entry or {}), "name": name, "source": str(path.name)})
            except ValidationError as exc:
                problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
                raise VariantError(f"{path}: {name}: {problems}") from None
            if variant.experiment not in EXPERIMENTS:
                raise VariantError(f"{path}: {name}.experiment: {variant.experiment!r} is none of "
                                   f"{', '.join(EXPERIMENTS)}")  # fmt: skip
            variants[name] = variant
    return variants


def variant(name: str, directory: Path = VARIANTS_DIR) -> Variant:
    known = load_variants(directory)
    if name not in known:
        raise VariantError(f"no variant named {name!r} under {directory}; written: {', '.join(sorted(known))}")
    return known[name]


def check_variant(v: Variant) -> ExperimentConfig:
    """The variant's config, or a VariantError saying which override or file is wrong."""
    try:
        return v.load()
    except ConfigError as exc:
        raise VariantError(f"{v.source}: {v.name}: {exc}") from None
