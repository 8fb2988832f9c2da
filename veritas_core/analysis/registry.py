"""Analyses over an episode store, by name: each a library function with typed inputs and a summary out.

An analysis reads what rollouts logged (episodes, steps, audits, trained models) and returns a JSON-able summary;
it runs no new episode (the experiments in flows/experiments.py do that). It is registered with its inputs, a
frozen dataclass whose fields are what a person sets (validated by pydantic, so an error names the field), and
with the tables that show its summary, as plain rows: the CLI builds one `veritas experiment NAME` command per
analysis from that record and renders the tables, so every analysis is run, summarised and shown by the same
code. A new analysis is one function with `@register_analysis` in a module `veritas_core/analysis/analyses.py`
imports, and one test.

The CLI builds its commands from the registered inputs when it starts, so the inputs are stdlib dataclasses and
this module and the catalogue import nothing heavy at load time (pydantic models there added 0.18 s to
`veritas --help`); pydantic, the store (pyarrow), MuJoCo and torch are imported when an analysis runs.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from veritas_core.config import ExperimentConfig
    from veritas_core.data.store import EpisodeStore


class AnalysisError(ValueError):
    """An analysis cannot run on this store with these inputs; the message says what is missing."""


class AnalysisInputError(AnalysisError):
    """The inputs themselves are wrong (a usage error): the message names each bad field."""


def given(description: str, default: Any = dataclasses.MISSING) -> Any:
    """An input field with its help text; a list default is copied for each instance."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"description": description})
    return field(default=default, metadata={"description": description})


@dataclass(frozen=True)
class InputField:
    name: str
    annotation: Any
    required: bool
    default: Any
    description: str


@dataclass(frozen=True)
class AnalysisInputs:
    """The base of every analysis's inputs (subclasses are `@dataclass(frozen=True)` too): a field nobody declared
    is an error, not ignored; `__post_init__` checks what types cannot say, raising ValueError("FIELD: why")."""

    __pydantic_config__: typing.ClassVar[dict] = {"extra": "forbid"}

    @classmethod
    def fields(cls) -> dict[str, InputField]:
        hints = typing.get_type_hints(cls)
        out = {}
        for f in dataclasses.fields(cls):
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            default = (
                None if required else (f.default if f.default_factory is dataclasses.MISSING else f.default_factory())
            )
            out[f.name] = InputField(f.name, hints[f.name], required, default, f.metadata.get("description", f.name))
        return out


@dataclass(frozen=True)
class SummaryTable:
    """One table of a summary, as plain text cells: the CLI draws it, a report could write it as Markdown."""

    title: str
    columns: tuple[str, ...]
    rows: list[tuple[str, ...]]


@dataclass
class AnalysisContext:
    """What an analysis reads besides its inputs: the config's store at one version, its data root, and (made
    on first use, since most analyses need neither) the verifier's camera and the config's planner."""

    experiment: ExperimentConfig
    store: EpisodeStore
    version: int

    @classmethod
    def of(cls, experiment: ExperimentConfig) -> AnalysisContext:
        from veritas_core.data.store import EpisodeStore, StoreError  # pyarrow: loaded when an analysis runs

        store = EpisodeStore(experiment.data_root / "store")
        if not store.exists():  # every analysis reads logged episodes: say where it looked
            raise AnalysisError(f"no episode store at {store.root}")
        try:
            version = store.version()
        except StoreError as exc:
            raise AnalysisError(str(exc)) from None
        return cls(experiment, store, version)

    @property
    def data_root(self) -> Path:
        return self.experiment.data_root

    @cached_property
    def camera(self):
        # MuJoCo is loaded only for the analyses that project paths into the image
        from veritas_core.envs.registry import suite_camera

        return suite_camera(self.experiment.sim.tasks[0], self.experiment.sim.image_size)

    def planner(self):
        from veritas_core.planning.planners import make_planner

        return make_planner(self.experiment.planner, cache_dir=self.data_root / "vlm_cache")


@dataclass(frozen=True)
class Analysis:
    name: str
    inputs: type[AnalysisInputs]
    run: Callable[[AnalysisContext, Any], dict]
    tables: Callable[[dict], list[SummaryTable]]
    # the summary's "experiment" field, where an older name is kept so committed summaries stay comparable
    summary_name: str
    notes: Callable[[dict], list[str]] = field(default=lambda summary: [])

    @property
    def description(self) -> str:
        return inspect.cleandoc(self.run.__doc__ or "")


ANALYSES: dict[str, Analysis] = {}


def register_analysis(
    name: str,
    inputs: type[AnalysisInputs],
    tables: Callable[[dict], list[SummaryTable]],
    *,
    summary_name: str | None = None,
    notes: Callable[[dict], list[str]] | None = None,
):
    """Register `run(context, inputs) -> summary` under `name`; its docstring is the command's help."""

    def decorate(run):
        if name in ANALYSES:
            raise ValueError(f"analysis {name!r} is registered twice")
        ANALYSES[name] = Analysis(name, inputs, run, tables, summary_name or name, notes or (lambda summary: []))
        return run

    return decorate


def analyses() -> dict[str, Analysis]:
    """Every registered analysis, by name (the package imports the catalogue, so they are registered here)."""
    return ANALYSES


def validate_inputs(name: str, values: dict) -> AnalysisInputs:
    """`values` as the analysis's inputs; an AnalysisInputError naming each bad field otherwise."""
    from pydantic import TypeAdapter, ValidationError  # when an analysis runs, not when the CLI starts

    known = analyses()
    if name not in known:
        raise AnalysisInputError(f"no analysis named {name!r}; registered: {', '.join(sorted(known))}")
    try:
        return TypeAdapter(known[name].inputs).validate_python(values)
    except ValidationError as exc:
        problems = "; ".join(
            ": ".join([*([".".join(map(str, e["loc"]))] if e["loc"] else []), e["msg"].removeprefix("Value error, ")])
            for e in exc.errors()
        )
        raise AnalysisInputError(f"{name}: {problems}") from None


def run_analysis(name: str, experiment: ExperimentConfig, values: dict) -> dict:
    """Validate `values`, open the config's store and run the analysis: its summary, with the analysis's name,
    the config's name, the store version read and the inputs it ran with."""
    inputs = validate_inputs(name, values)
    analysis = ANALYSES[name]
    context = AnalysisContext.of(experiment)
    summary = analysis.run(context, inputs)
    return {
        "experiment": analysis.summary_name,
        "config": experiment.name,
        "store_version": context.version,
        "inputs": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(inputs).items()},
        **summary,
    }


def cell(value: float | None, interval=None, digits: int = 2) -> str:
    """A number and its interval as a table shows them: `0.42 [0.31, 0.55]`, `-` when there is none."""
    text = "-" if value is None else f"{value:.{digits}f}"
    if interval and interval[0] is not None:
        text += f" [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"
    return text
