"""`veritas experiment ...`: the paper's experiments as Prefect flows, and the committed results."""

from __future__ import annotations

import inspect
import json
import shlex
import sys
import typing
from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flows.cli.common import (
    ConfigPath,
    JsonFlag,
    SetOption,
    _load_or_exit,
    _prefect_server,
    _print_json,
    _print_table,
    _progress,
    _show,
    app,
    console,
)
from flows.cli.reference import _first_sentence
from veritas_core.analysis.registry import AnalysisError, AnalysisInputError, analyses, run_analysis
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.steering.condition import Condition, ConditionError

experiment_app = typer.Typer(help="Experiments behind the published figures (slow; seeds and CIs reported).",
                             no_args_is_help=True)  # fmt: skip
app.add_typer(experiment_app, name="experiment")


# The paper's experiments (flows/experiments.py EXPERIMENTS has one flow each): a choice, so --help and a typo's
# error list them all.
EXPERIMENT_NAMES = ("verifiers", "n-sweep", "horizon-sweep", "rounds", "data-scaling", "finetune-recipes")
ExperimentName = Enum("ExperimentName", {n.replace("-", "_"): n for n in EXPERIMENT_NAMES}, type=str)


@experiment_app.command("steering")
def experiment_steering(
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: Annotated[Path | None, typer.Option(help="a LeRobot pretrained_model folder")] = None,
    episodes_per_task: Annotated[int, typer.Option(help="evaluation layouts per task")] = 50,
    base_seeds: Annotated[int, typer.Option(help="unsteered runs per layout (the ceiling uses min(N, this))")] = 8,
    steer_seeds: Annotated[int, typer.Option(help="steered runs per layout, paired with base runs")] = 3,
    verifier: Annotated[
        list[str] | None, typer.Option(help="label=condition, e.g. v16=veritas:n=16 (repeatable)")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON report here too")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Base vs steered success per task, paired on layouts and sampling seeds, beside the ceiling."""
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.pipeline.experiments import steering_experiment

    experiment = _load_or_exit(config, set_)
    experiment = experiment.model_copy(update={
        "evaluate": experiment.evaluate.model_copy(update={"episodes_per_task": episodes_per_task})})  # fmt: skip
    ckpt = str(checkpoint or resolve_checkpoint(experiment))
    conditions = {}
    for item in verifier or ["veritas=steered"]:
        label, _, condition = item.partition("=")
        try:  # parsed where the person wrote it: a malformed condition fails before any episode
            conditions[label] = str(Condition.parse(condition or label))
        except ConditionError as exc:
            typer.echo(f"error: --verifier {item}: {exc}", err=True)
            raise typer.Exit(2) from None
    try:
        with _progress(json_out) as progress:
            report = steering_experiment(
                experiment, ckpt, conditions, base_seeds=base_seeds, steer_seeds=steer_seeds,
                root=experiment.data_root, workers=experiment.rollout.workers, on_progress=progress,
            )  # fmt: skip
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=2))
    if json_out:
        _print_json(report)
        return
    table = Table(title=f"steering, N={report['n']}, {episodes_per_task} layouts/task")
    fmt = lambda r: f"{r['rate']:.2f} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}]"  # noqa: E731
    labels = list(conditions)
    for column in ("task", "base", *labels, *(f"{lb} - base" for lb in labels), "ceiling"):
        table.add_column(column)
    for task, e in report["tasks"].items():
        ceiling = next(v for k, v in e.items() if k.startswith("ceiling"))
        diffs = [e[f"{lb}_minus_base_paired"] for lb in labels]
        table.add_row(task, fmt(e["base"]), *(fmt(e[lb]) for lb in labels),
                      *(f"{d['mean']:+.2f} [{d['ci95_low']:+.2f}, {d['ci95_high']:+.2f}]" for d in diffs),
                      fmt(ceiling))  # fmt: skip
    _show(table)


@experiment_app.command("run")
def experiment_run(
    name: Annotated[ExperimentName, typer.Argument(help="which of the paper's experiments")],
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: Annotated[Path | None, typer.Option(help="checkpoint to evaluate (default: the config's base)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """One of the paper's experiments as a Prefect flow (cached like the flywheel): its table with 95% CIs,
    paired differences, plots, report.md and UI artifacts. Sizes come from the config (configs/smoke.yaml runs
    every experiment tiny; configs/paper.yaml at the paper's scale)."""
    _run_experiment(name.value, config, list(set_ or []), checkpoint, json_out)


def _run_experiment(name: str, config: Path, overrides: list[str], checkpoint: Path | None, json_out: bool,
                    config_as_written: str | None = None) -> None:  # fmt: skip
    """Run experiment `name`; the report records the command with the config as the person wrote it."""
    experiment = _load_or_exit(config, overrides)
    api = _prefect_server()
    from flows.experiments import EXPERIMENTS, command_line
    from flows.flywheel import task_runner

    command = command_line(name, config_as_written or str(config), overrides)
    try:
        run = EXPERIMENTS[name].with_options(task_runner=task_runner(experiment))
        result = run(experiment.model_dump(mode="json"), str(checkpoint) if checkpoint else None, command)
    except ValueError as exc:  # a bad condition string, named before anything runs
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if json_out:
        _print_json({k: v for k, v in result.items() if k != "markdown"})
        return
    console.print(result["markdown"], highlight=False, markup=False)
    console.print(f"report {result['report']}; Prefect: {api or 'temporary server (make ui to browse)'}",
                  highlight=False)  # fmt: skip


@experiment_app.command("variants")
def experiment_variants(
    check: Annotated[
        bool, typer.Option(help="also load each variant's config and compare it with its summary's")
    ] = False,
    json_out: JsonFlag = False,
) -> None:
    """The named experiment variants under configs/variants/ (the experiment, its profile, its overrides, the
    committed summary it produced): what `veritas experiment variant NAME` runs. With --check, whether today's
    profile still gives the config that summary recorded (`same`) or has moved since (`moved`)."""
    from veritas_core.pipeline.variants import VariantError, check_variant, load_variants

    try:
        variants = load_variants()
        listing = {}
        for name, v in variants.items():
            entry = {"experiment": v.experiment, "config": v.config, "set": v.overrides, "result": v.result,
                     "description": v.description, "file": v.source}  # fmt: skip
            if check:
                check_variant(v)
                same = v.matches_record()
                entry["recorded_config"] = None if same is None else ("same" if same else "moved")
            listing[name] = entry
    except VariantError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if json_out:
        _print_json(listing)
        return
    columns = ("name", "experiment", "profile", "overrides", "summary", *(("recorded config",) if check else ()))
    rows = [(name, e["experiment"], e["config"], str(len(e["set"])), e["result"] or "-",
             *((e["recorded_config"] or "-",) if check else ())) for name, e in listing.items()]  # fmt: skip
    _print_table(f"{len(rows)} experiment variants (configs/variants/)", columns, rows)


@experiment_app.command("variant")
def experiment_variant(
    name: Annotated[str, typer.Argument(help="a variant's name (veritas experiment variants lists them)")],
    set_: SetOption = None,
    checkpoint: Annotated[Path | None, typer.Option(help="checkpoint to evaluate (default: the config's base)")] = None,
    print_only: Annotated[bool, typer.Option("--print", help="print the command it stands for, run nothing")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Run a named experiment variant: `veritas experiment run` with its experiment, profile and overrides (then
    any --set given here). The report records the expanded command, so it reruns without the variant file."""
    from veritas_core.pipeline.variants import REPO, VariantError, check_variant, variant

    try:
        chosen = variant(name)
        check_variant(chosen)
    except VariantError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    extra = list(set_ or [])
    if print_only:
        typer.echo(chosen.command(extra))
        return
    _run_experiment(chosen.experiment, REPO / chosen.config, [*chosen.overrides, *extra], checkpoint, json_out,
                    config_as_written=chosen.config)  # fmt: skip


@experiment_app.command("recipes")
def experiment_recipes(json_out: JsonFlag = False) -> None:
    """The named fine-tuning recipes (experiments.finetune_recipes picks those `finetune-recipes` compares): what
    each sets in the config's finetune section and selection rule."""
    from veritas_core.training.recipes import RECIPES

    rows = {name: {"description": r.description, "sets": r.settings()} for name, r in RECIPES.items()}
    if json_out:
        _print_json(rows)
        return
    table = Table("recipe", "sets", "what it is")
    for name, row in rows.items():
        table.add_row(name, "\n".join(row["sets"]) or "-", row["description"])
    console.print(table)


@experiment_app.command("results")
def experiment_results(
    doc: Annotated[Path, typer.Option(help="Markdown file whose results section is regenerated")] = Path(
        "docs/results.md"
    ),
    results: Annotated[Path, typer.Option(help="folder of the committed result summaries")] = Path("results"),
    picture: Annotated[Path, typer.Option(help="the README's success picture")] = Path("docs/img/success.png"),
    collect: Annotated[
        bool, typer.Option(help="first refresh results/ from the latest experiment outputs under the data root")
    ] = True,
    config_name: Annotated[str | None, typer.Option("--config-name", help="only this config's results")] = None,
) -> None:
    """Refresh results/ (one small JSON summary per experiment, no absolute paths) from the latest outputs under
    <data root>/experiments/, derive results/headline.json, regenerate the results section of docs/results.md
    and the README's picture from results/ alone: nothing in them is typed by hand."""
    from veritas_core.analysis.report import replace_results_section
    from veritas_core.analysis.results import collect as collect_results
    from veritas_core.analysis.results import plot_overall, render_section, write_headline
    from veritas_core.runtime_env import data_root

    written = collect_results(data_root() / "experiments", results, config_name) if collect else []
    headline = write_headline(results)
    section = render_section(results)
    try:
        replace_results_section(doc, section)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    plotted = plot_overall(results, picture) or "none (no verifier comparison)"
    typer.echo(f"{results}: {len(written)} summaries refreshed, {headline}; {doc}: results section regenerated "
               f"({section.count('### ')} experiments); picture {plotted}")  # fmt: skip


# --- the registered analyses (veritas_core/analysis/registry.py): one command each, built from its inputs ------


def _option(field):
    """The typer parameter (annotation, default) for one input field: repeatable lists, --x/--no-x flags, and
    `None` for anything not typed, so that the field's default applies and validation names the field."""
    annotation, description = field.annotation, field.description
    if typing.get_origin(annotation) is list:
        return Annotated[annotation | None, typer.Option(help=description)], None
    if field.required:
        return Annotated[annotation, typer.Option(help=description)], inspect.Parameter.empty
    if annotation is bool:
        return Annotated[bool, typer.Option(help=description)], field.default
    # in parentheses: typer's rich help reads square brackets as markup
    shown = "" if field.default is None else f" (default: {field.default})"
    return Annotated[annotation | None, typer.Option(help=description + shown)], None


def _analysis_command(analysis):
    """`veritas experiment NAME`: validate the inputs, run the analysis on the config's store, write the summary
    (with the command as typed) and draw its tables. The same body for every analysis."""
    fields = analysis.inputs.fields()

    def command(**values) -> None:
        config, set_, out, json_out = (values.pop(k) for k in ("config", "set_", "out", "json_out"))
        experiment = _load_or_exit(config, set_)
        try:
            summary = run_analysis(analysis.name, experiment, {k: v for k, v in values.items() if v is not None})
        except AnalysisInputError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None
        except AnalysisError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        # shell-quoted, so the recorded command runs as typed
        summary["command"] = f"veritas experiment {analysis.name} " + shlex.join(sys.argv[3:])
        if out:
            atomic_write_bytes(out, json.dumps(summary, indent=1).encode())
        if json_out:
            _print_json(summary)
            return
        for table in analysis.tables(summary):
            _print_table(table.title, table.columns, table.rows)
        for line in analysis.notes(summary):
            console.print(line, highlight=False, markup=False)

    keyword = inspect.Parameter.KEYWORD_ONLY
    parameters = [inspect.Parameter("config", keyword, annotation=ConfigPath),
                  inspect.Parameter("set_", keyword, annotation=SetOption, default=None)]  # fmt: skip
    for name, field in fields.items():
        annotation, default = _option(field)
        parameters.append(inspect.Parameter(name, keyword, annotation=annotation, default=default))
    out_help = "write the JSON summary here (e.g. under results/audit/)"
    parameters += [inspect.Parameter("out", keyword, annotation=Annotated[Path | None, typer.Option(help=out_help)],
                                     default=None),
                   inspect.Parameter("json_out", keyword, annotation=JsonFlag, default=False)]  # fmt: skip
    command.__signature__ = inspect.Signature(parameters)
    command.__doc__ = analysis.description
    command.__name__ = f"experiment_{analysis.name.replace('-', '_')}"
    return command


for _analysis in analyses().values():
    experiment_app.command(_analysis.name)(_analysis_command(_analysis))


@experiment_app.command("analyses")
def experiment_analyses(json_out: JsonFlag = False) -> None:
    """The registered analyses of the store (each also a `veritas experiment NAME` command): what each reads and
    the inputs it takes."""
    listing = {name: {"summary": _first_sentence(a.description),
                      "inputs": {k: {"type": getattr(f.annotation, "__name__", None) if isinstance(f.annotation, type)
                                     else str(f.annotation).replace("typing.", ""), "default": f.default,
                                     "required": f.required, "help": f.description}
                                 for k, f in a.inputs.fields().items()}}
               for name, a in analyses().items()}  # fmt: skip
    if json_out:
        _print_json(listing)
        return
    rows = [(name, entry["summary"], ", ".join(("--" if i["required"] else "[--") + k.replace("_", "-")
                                               + ("" if i["required"] else "]") for k, i in entry["inputs"].items()))
            for name, entry in listing.items()]  # fmt: skip
    _print_table("analyses of the store: veritas experiment NAME -c CONFIG ...", ("name", "what", "inputs"), rows)
