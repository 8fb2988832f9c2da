"""`veritas experiment ...`: the paper's experiments as Prefect flows, and the committed results."""

from __future__ import annotations

import json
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
    _progress,
    _show,
    app,
    console,
)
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
    experiment = _load_or_exit(config, set_)
    api = _prefect_server()
    from flows.experiments import EXPERIMENTS, command_line
    from flows.flywheel import task_runner

    name = name.value
    command = command_line(name, str(config), list(set_ or []))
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


def _replay_report(name: str, experiment, version: int | None, out: Path | None, report: dict,
                   command: str | None = None, **meta) -> dict:  # fmt: skip
    """A replay's summary: what it is, the config, the store version and the command as typed (shell-quoted, so it
    runs as recorded), then `meta` and the report; written atomically to `out` when given."""
    import shlex
    import sys

    report = {"experiment": name, "config": experiment.name, **meta, "store_version": version,
              "command": f"veritas experiment {command or name} " + shlex.join(sys.argv[3:]), **report}  # fmt: skip
    if out:
        from veritas_core.atomic_io import atomic_write_bytes

        atomic_write_bytes(out, json.dumps(report, indent=1).encode())
    return report


def _cell(value: float | None, interval, digits: int) -> str:
    text = "-" if value is None else f"{value:.{digits}f}"
    if interval and interval[0] is not None:
        text += f" [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"
    return text


@experiment_app.command("replay-selection")
def experiment_replay_selection(
    config: ConfigPath,
    model: Annotated[str, typer.Option(help="the counterfactual model as conditions name it (learned/...pt)")],
    set_: SetOption = None,
    checkpoint: Annotated[str | None, typer.Option(help="only episodes of this checkpoint id")] = None,
    split: Annotated[str | None, typer.Option(help="only this split: test, or eval (the development layouts)")] = None,
    batch: Annotated[list[str] | None, typer.Option(help="only these batch ids (repeatable)")] = None,
    n: Annotated[list[int] | None, typer.Option(help="candidate counts to replay (repeatable; default 2 4 8)")] = None,
    trace: Annotated[bool, typer.Option(help="also the paper's trace score combined with the student's")] = False,
    trace_preset: Annotated[str | None, typer.Option(help="the trace's VERITAS preset (e.g. informative)")] = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Selection rules (argmax, lcb, worst, conservative, soft best-of-N, adaptive N) replayed offline on the
    audited decisions a counterfactual model steered: each rule's potential gain over the policy's own sample,
    harm, and candidates drawn (veritas_core/analysis/selection_replay.py). Decision-level, not success."""
    from veritas_core.analysis.selection_replay import replay_store, steered_episodes, trace_scores
    from veritas_core.data.store import EpisodeStore

    experiment = _load_or_exit(config, set_)
    store = EpisodeStore(experiment.data_root / "store")
    version = store.version()
    episodes = steered_episodes(store, model, checkpoint, split, batch, version)
    try:
        traced = None
        if trace:  # the paper form, planned by the config's planner (the offline stand-in by default)
            from veritas_core.pipeline.flywheel import verifier_camera
            from veritas_core.planning.planners import make_planner

            planner = make_planner(experiment.planner, cache_dir=experiment.data_root / "vlm_cache")
            traced = trace_scores(store, episodes, version, verifier_camera(experiment), planner, trace_preset)
        report = replay_store(store, episodes, str(experiment.data_root / model), version,
                              n_values=tuple(n or (2, 4, 8)), trace=traced)  # fmt: skip
    except (ValueError, FileNotFoundError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    report = _replay_report("selection-replay", experiment, version, out, report, "replay-selection",
                            checkpoint=checkpoint,
                            trace_verifier=("veritas" + (f":preset={trace_preset}" if trace_preset else ""))
                            if trace else None, split=split, batches=sorted(batch or []),
                            model_path=model)  # fmt: skip
    if json_out:
        _print_json(report)
        return
    for count, entry in report["by_n"].items():
        table = Table(title=f"n = {count}: {entry['decisions']} decisions of {entry['episodes']} episodes, "
                            f"oracle gain {entry['oracle_gain']:.3f}")  # fmt: skip
        for column in ("rule", "gain [95% CI]", "efficiency [95% CI]", "harm", "stage up", "stage down", "drawn"):
            table.add_column(column)
        for rule, m in entry["rules"].items():
            table.add_row(rule, _cell(m["gain"], m["gain_ci95"], 3), _cell(m["efficiency"], m["efficiency_ci95"], 2),
                          f"{m['harm']:.3f}", f"{m['stage_up']:.3f}", f"{m['stage_down']:.3f}",
                          f"{m['drawn']:.1f}")  # fmt: skip
        _show(table)
    if report["trace"]:
        table = Table(title=f"student + w x trace (argmax), {report['trace']['decisions']} decisions at n = N")
        for column in ("combination", "gain [95% CI]", "efficiency [95% CI]", "harm", "kendall tau"):
            table.add_column(column)
        for label, m in report["trace"].items():
            if label != "decisions":
                table.add_row(label, _cell(m["gain"], m["gain_ci95"], 3),
                              _cell(m["efficiency"], m["efficiency_ci95"], 2), f"{m['harm']:.3f}",
                              f"{m['kendall_tau']:.3f}")  # fmt: skip
        _show(table)


@experiment_app.command("input-ceiling")
def experiment_input_ceiling(
    config: ConfigPath,
    checkpoint: Annotated[str, typer.Option(help="checkpoint id whose audited episodes are used")],
    model: Annotated[str, typer.Option(help="held-out decisions: the audited episodes this model steered")],
    test_split: Annotated[str, typer.Option(help="split of the held-out episodes")] = "test",
    batch: Annotated[list[str] | None, typer.Option(help="only these held-out batch ids (repeatable)")] = None,
    set_: SetOption = None,
    steps: Annotated[int, typer.Option(help="gradient steps per ensemble member")] = 2000,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/)")] = None,
) -> None:
    """PRIVILEGED reference: the counterfactual student retrained with the simulator's scene state appended to
    its inputs (re-simulated from the logged actions), against the student, on the same held-out decisions: which
    link holds its ranking (veritas_core/analysis/input_ceiling.py). Trained on the checkpoint's audited plain
    collection episodes (round 0), as the verifier comparison trains the student."""
    from veritas_core.analysis.input_ceiling import input_ceiling
    from veritas_core.analysis.selection_replay import steered_episodes
    from veritas_core.data.store import EpisodeStore
    from veritas_core.pipeline.flywheel import verifier_camera

    experiment = _load_or_exit(config, set_)
    store = EpisodeStore(experiment.data_root / "store")
    version = store.version()
    rows = store.episodes(version, frames=False).select(
        ["episode_id", "checkpoint_id", "verifier", "n", "split", "audit_s", "round"]).to_pylist()  # fmt: skip
    train = _audited_collection(rows, checkpoint, "0:first_sample")
    test = steered_episodes(store, model, checkpoint, test_split, batch, version)
    if not train or not test:
        typer.echo(f"error: {len(train)} audited collection and {len(test)} held-out episodes found", err=True)
        raise typer.Exit(1)
    report = input_ceiling(store, train, test, verifier_camera(experiment), version, steps=steps)
    report = _replay_report("input-ceiling", experiment, version, out, report, checkpoint=checkpoint,
                            held_out={"model": model, "split": test_split, "batches": sorted(batch or [])})  # fmt: skip
    table = Table(title=f"PRIVILEGED reference: {report['test_decisions']} held-out decisions, argmax at N")
    for column in ("student", "kendall tau", "efficiency [95% CI]", "harm", "conservative: efficiency"):
        table.add_column(column)
    for name, m in report["students"].items():
        a, c = m["argmax"], m["conservative"]
        table.add_row(name, f"{m['kendall_tau']:.3f}", _cell(a["efficiency"], a["efficiency_ci95"], 2),
                      f"{a['harm']:.3f}", _cell(c["efficiency"], c["efficiency_ci95"], 2))  # fmt: skip
    _show(table)


def _audited_collection(rows: list[dict], checkpoint: str, spec: str) -> list[str]:
    """Episode ids of `ROUND:VERIFIER[+ROUND:VERIFIER...]`, audited collection episodes of `checkpoint`; a trailing
    `/2` keeps every other episode (half the labels)."""
    spec, half = (spec[:-2], True) if spec.endswith("/2") else (spec, False)
    ids = []
    for part in spec.split("+"):
        round_k, _, verifier = part.partition(":")
        ids += sorted(r["episode_id"] for r in rows
                      if r["checkpoint_id"] == checkpoint and r["split"] == "train" and r["round"] == int(round_k)
                      and r["verifier"] == verifier and (r["audit_s"] or 0) > 0)  # fmt: skip
    return ids[::2] if half else ids


@experiment_app.command("label-scaling")
def experiment_label_scaling(
    config: ConfigPath,
    checkpoint: Annotated[str, typer.Option(help="checkpoint id whose audited collection episodes are used")],
    train: Annotated[
        list[str], typer.Option(help="NAME=ROUND:VERIFIER, several joined by +, a trailing /2 for half (repeatable)")
    ],
    test: Annotated[str, typer.Option(help="held-out ROUND:VERIFIER (other collection layouts)")] = "0:first_sample",
    set_: SetOption = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/)")] = None,
) -> None:
    """The counterfactual student trained on growing sets of simulator labels (audited collection episodes of the
    flywheel's rounds), all scored on the same held-out collection decisions of another round's layouts: does more
    labelled data lift its ranking? Collection layouts only (veritas_core/analysis/selection_replay.py)."""
    from veritas_core.analysis.selection_replay import label_scaling
    from veritas_core.data.store import EpisodeStore
    from veritas_core.pipeline.flywheel import verifier_camera

    experiment = _load_or_exit(config, set_)
    store = EpisodeStore(experiment.data_root / "store")
    version = store.version()
    rows = store.episodes(version, frames=False).select(
        ["episode_id", "checkpoint_id", "verifier", "split", "audit_s", "round"]).to_pylist()  # fmt: skip
    sets = {name: _audited_collection(rows, checkpoint, spec) for name, _, spec in (t.partition("=") for t in train)}
    held_out = _audited_collection(rows, checkpoint, test)
    empty = [name for name, ids in sets.items() if not ids] + ([] if held_out else ["--test"])
    if empty:
        typer.echo(f"error: no audited collection episodes for {', '.join(empty)}", err=True)
        raise typer.Exit(1)
    report = label_scaling(store, sets, held_out, verifier_camera(experiment), version)
    report = _replay_report("label-scaling", experiment, version, out, report, checkpoint=checkpoint,
                            train=train, test=test)  # fmt: skip
    table = Table(title=f"student by labels: {report['test_decisions']} held-out decisions ({test}), argmax at N")
    for column in ("trained on", "episodes", "kendall tau", "efficiency [95% CI]", "harm"):
        table.add_column(column)
    for name, m in report["students"].items():
        a = m["argmax"]
        table.add_row(name, str(m["train_episodes"]), f"{m['kendall_tau']:.3f}",
                      _cell(a["efficiency"], a["efficiency_ci95"], 2), f"{a['harm']:.3f}")  # fmt: skip
    _show(table)


@experiment_app.command("reach-check")
def experiment_reach_check(
    config: ConfigPath,
    checkpoint: Annotated[str, typer.Option(help="a checkpoint id (pretrain-... or ft-...) evaluated in the store")],
    set_: SetOption = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/audit/)")] = None,
) -> None:
    """Where a policy's arm went in its unsteered (N = 1) episodes in the store: how they ended (taxonomy), how
    close the end effector's logged pixel path came to the named source and to a distractor, and what a
    wrong-object ending moved, all from the logged frames and proprioception (no simulator state). For any policy,
    scene or not: a base rate near zero reads here as not reaching, or reaching and not grasping."""
    from collections import Counter

    from veritas_core.analysis.grounding_check import moved_check, reach_check
    from veritas_core.analysis.taxonomy import failure_kind
    from veritas_core.data.store import EpisodeStore, StoreError

    experiment = _load_or_exit(config, set_)
    store = EpisodeStore(experiment.data_root / "store")
    try:
        version = store.version()
        rows = [e for e in store.episodes(version, frames=True).to_pylist()
                if e["checkpoint_id"] == checkpoint and e["n"] == 1]  # fmt: skip
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    if not rows:
        typer.echo(f"error: no unsteered episodes of {checkpoint} in {store.root}", err=True)
        raise typer.Exit(1)
    report = {"episodes": len(rows), "successes": sum(bool(e["success"]) for e in rows),
              "tasks": dict(Counter(e["task"] for e in rows)),
              "endings": dict(Counter(failure_kind(e) for e in rows)),
              "reach": reach_check(store, rows), "moved": moved_check(store, rows)}  # fmt: skip
    report = _replay_report("reach-check", experiment, version, out, report, checkpoint=checkpoint)
    table = Table(title=f"{checkpoint}: {report['successes']} of {report['episodes']} unsteered episodes succeeded")
    for column in ("episodes ended", "episodes", "closest to the source (px, median)",
                   "closest to a distractor (px, median)", "reached the source"):  # fmt: skip
        table.add_column(column)
    for group, m in report["reach"].items():
        distractor = m["median_closest_to_distractor_px"]
        table.add_row(group.replace("_", " "), str(m["episodes"]), f"{m['median_closest_to_source_px']:.1f}",
                      "-" if distractor is None else f"{distractor:.1f}", f"{m['reached_source']:.2f}")  # fmt: skip
    _show(table)
    console.print("endings: " + ", ".join(f"{k} {v}" for k, v in sorted(report["endings"].items())), highlight=False)


@experiment_app.command("compare-checkpoints")
def experiment_compare_checkpoints(
    config: ConfigPath,
    a: Annotated[str, typer.Option(help="the reference checkpoint id (pretrain-... or ft-...)")],
    b: Annotated[str, typer.Option(help="the checkpoint compared with it")],
    split: Annotated[str, typer.Option(help="the store's split: eval (development layouts) or test")] = "eval",
    set_: SetOption = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/extra/)")] = None,
) -> None:
    """Two policies' unsteered (N = 1) evaluation episodes in the store, paired by task, layout and sampling seed:
    success(b) - success(a) per task with paired 95% bootstrap intervals. For a knob of the base policy (data,
    augmentation, steps) measured on the same layouts, where two separate tables' intervals overlap and say less."""
    from veritas_core.analysis.comparison import differences_of_rows
    from veritas_core.analysis.stats import rate_with_interval
    from veritas_core.data.store import EpisodeStore, StoreError

    experiment = _load_or_exit(config, set_)
    store = EpisodeStore(experiment.data_root / "store")
    try:
        version = store.version()
        rows = store.episodes(version, frames=False).to_pylist()
    except StoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    chosen = {name: [e for e in rows if e["checkpoint_id"] == name and e["n"] == 1 and e["split"] == split]
              for name in (a, b)}  # fmt: skip
    for name, episodes in chosen.items():
        if not episodes:
            typer.echo(f"error: no unsteered {split} episodes of {name} in {store.root}", err=True)
            raise typer.Exit(1)
    differences = differences_of_rows(chosen[a], chosen[b])
    if not differences:
        typer.echo(f"error: {a} and {b} share no (task, layout, sampling seed) in {store.root}", err=True)
        raise typer.Exit(1)

    # each rate over the paired layouts only, the episodes its difference counts
    keyed = {name: {(e["task"], e["label"], e["sample_seed"]): bool(e["success"]) for e in episodes}
             for name, episodes in chosen.items()}  # fmt: skip
    shared = keyed[a].keys() & keyed[b].keys()

    def rates(outcomes: dict[tuple, bool]) -> dict:
        tasks = sorted({key[0] for key in shared})
        table = {t: rate_with_interval(sum(outcomes[k] for k in shared if k[0] == t),
                                       sum(1 for k in shared if k[0] == t)) for t in tasks}  # fmt: skip
        table["overall"] = rate_with_interval(sum(outcomes[k] for k in shared), len(shared))
        return table

    report = {"split": split, "success": {a: rates(keyed[a]), b: rates(keyed[b])}, "difference": differences}
    report = _replay_report("compare-checkpoints", experiment, version, out, report, a=a, b=b)
    table = Table(title=f"unsteered success, {b} - {a}, paired on {split} layouts and sampling seeds")
    for column in ("task", a, b, "difference [95%]"):
        table.add_column(column)
    for task, d in differences.items():
        ra, rb = report["success"][a][task], report["success"][b][task]
        table.add_row(task, f"{ra['rate']:.3f} ({ra['successes']}/{ra['trials']})",
                      f"{rb['rate']:.3f} ({rb['successes']}/{rb['trials']})",
                      f"{d['mean']:+.3f} [{d['ci95_low']:+.3f}, {d['ci95_high']:+.3f}]")  # fmt: skip
    _show(table)


@experiment_app.command("grounding-check")
def experiment_grounding_check(
    config: ConfigPath,
    summary: Annotated[Path, typer.Option(help="a flywheel round's summary.json (in its report folder)")],
    label: Annotated[str, typer.Option(help="whose evaluation episodes: a condition label of that round")] = (
        "fine-tuned"
    ),
    decisions: Annotated[int, typer.Option(min=1, help="decisions read per episode, from its start")] = 6,
    set_: SetOption = None,
    out: Annotated[Path | None, typer.Option(help="write the JSON summary here (e.g. under results/audit/)")] = None,
) -> None:
    """Which objects a round's base and fine-tuned scene policies attend to on the logged frames of its evaluation
    episodes, and how close each condition's arm came to the source and to a distractor, by how the episodes
    ended, and whether a distractor started beside the source: a wrong-object ending with the named object attended
    and reached is not a grounding failure (veritas_core/analysis/grounding_check.py). Reads no simulator state."""
    from veritas_core.analysis.grounding_check import (
        MOVED_PX,
        attention_check,
        clutter_check,
        moved_check,
        reach_check,
        sweep_check,
    )
    from veritas_core.data.store import EpisodeStore

    experiment = _load_or_exit(config, set_)
    try:
        round_summary = json.loads(Path(summary).read_text())
        batches = round_summary["eval_batches"]
        checkpoints = {
            "base": Path(round_summary["checkpoint_in"]),
            "fine-tuned": Path(round_summary["checkpoint_out"]),
        }
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        typer.echo(f"error: {summary} is not a flywheel round's summary.json ({exc!r})", err=True)
        raise typer.Exit(1) from None
    ids = {b["batch_id"] for b in batches if b.get("label") == label}
    if not ids:
        labels = sorted({b.get("label") for b in batches})
        typer.echo(f"error: no evaluation batches labelled {label!r} in {summary}; labels: {', '.join(labels)}",
                   err=True)  # fmt: skip
        raise typer.Exit(1)
    store = EpisodeStore(experiment.data_root / "store")
    version = store.version()
    rows = store.episodes(version, frames=True).to_pylist()  # with the final frames, for what moved
    episodes = [e for e in rows if e["batch_id"] in ids]
    try:
        report = attention_check(store, episodes, checkpoints, decisions=decisions)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    by_label = {b.get("label"): set() for b in batches}
    for b in batches:
        by_label[b.get("label")].add(b["batch_id"])
    report["reach"] = {name: reach_check(store, [e for e in rows if e["batch_id"] in ids])
                       for name, ids in by_label.items()}  # fmt: skip
    report["clutter"] = {name: clutter_check(store, [e for e in rows if e["batch_id"] in ids])
                         for name, ids in by_label.items()}  # fmt: skip
    report["moved"] = {name: moved_check(store, [e for e in rows if e["batch_id"] in ids])
                       for name, ids in by_label.items()}  # fmt: skip
    report["sweep"] = {name: sweep_check(store, [e for e in rows if e["batch_id"] in ids])
                       for name, ids in by_label.items()}  # fmt: skip
    from veritas_core.pipeline.versions import checkpoint_id

    report = _replay_report("grounding-check", experiment, version, out, report, label=label,
                            checkpoints={k: checkpoint_id(v) for k, v in checkpoints.items()})  # fmt: skip
    table = Table(title=f"slot attention on {report['episodes']} logged episodes ({label}), first {decisions} "
                        f"decisions each")  # fmt: skip
    for column in ("checkpoint", "episodes ended", "episodes", "decisions", "source right", "target right",
                   "mean weight on the source"):  # fmt: skip
        table.add_column(column)
    for name, groups in report["attention"].items():
        for group, m in groups.items():
            cells = [m[k] for k in ("source_right", "target_right", "mean_source_weight")]
            table.add_row(name, group.replace("_", " "), str(m["episodes"]), str(m["decisions"]),
                          *("-" if v is None else f"{v:.3f}" for v in cells))  # fmt: skip
    _show(table)
    console.print(f"wrong-object endings that never grasped the source: {report['wrong_object_never_grasped']}",
                  highlight=False)  # fmt: skip
    reach = Table(title="where the arm went: the end effector's pixel path against the first frame's detections")
    for column in ("episodes of", "episodes ended", "episodes", "closest to the source (px, median)",
                   "closest to a distractor (px, median)", "reached the source"):  # fmt: skip
        reach.add_column(column)
    for name, groups in report["reach"].items():
        for group, m in groups.items():
            distractor = m["median_closest_to_distractor_px"]
            reach.add_row(name, group.replace("_", " "), str(m["episodes"]), f"{m['median_closest_to_source_px']:.1f}",
                          "-" if distractor is None else f"{distractor:.1f}", f"{m['reached_source']:.2f}")  # fmt: skip
    _show(reach)
    clutter = Table(title="the source beside a distractor at the start (detector, first frame) or not")
    for column in ("episodes of", "source", "episodes", "grasped [95% CI]", "success", "wrong object"):
        clutter.add_column(column)
    for name, split in report["clutter"].items():
        for where in ("near", "far"):
            m = split[where]
            clutter.add_row(name, f"{where} (<= {split['threshold_px']:.0f} px)" if where == "near" else where,
                            str(m["episodes"]), _cell(m["grasped"], m["grasped_ci95"], 2),
                            "-" if m["success"] is None else f"{m['success']:.2f}", str(m["wrong_object"]))  # fmt: skip
    _show(clutter)
    sweep = Table(title="low over a distractor: the finger tips' lowest height where the path crosses its box")
    for column in ("episodes of", "episodes ended", "episodes", "passed over one", "below its top",
                   "clearance (cm, median)"):  # fmt: skip
        sweep.add_column(column)
    for name, groups in report["sweep"].items():
        for group, m in groups.items():
            share, clearance = m["swept_share_of_passes"], m["median_clearance_cm"]
            sweep.add_row(name, group.replace("_", " "), str(m["episodes"]), str(m["passed_over_a_distractor"]),
                          f"{m['swept_a_distractor']}" + ("" if share is None else f" ({share:.2f})"),
                          "-" if clearance is None else f"{clearance:.1f}")  # fmt: skip
    _show(sweep)
    moved = Table(title="what a wrong-object ending moved (detector, first against final frame)")
    for column in ("episodes of", "wrong-object endings", "target moved most", "a distractor moved most",
                   f"episodes that moved a distractor (> {MOVED_PX:.0f} px)"):  # fmt: skip
        moved.add_column(column)
    for name, m in report["moved"].items():
        w = m["wrong_object_moved_most"]
        moved.add_row(name, str(sum(w.values())), str(w["target"]), str(w["distractor"]),
                      f"{m['moved_a_distractor']} of {m['episodes']}")  # fmt: skip
    _show(moved)
