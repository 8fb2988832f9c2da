"""`veritas rollout`, `eval`, `spread`, `plan`: episodes through the flywheel's batch runner, and one plan."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flows.cli.common import (
    ConfigPath,
    JsonFlag,
    SetOption,
    _load_or_exit,
    _print_json,
    _progress,
    _show,
    app,
)
from veritas_core.steering.condition import Condition


def _rollout_batches(experiment, checkpoint: Path | None, *, purpose: str, condition: str, episodes: int | None,
                     round_: int, repeat: int, workers: int | None, quiet: bool) -> dict:  # fmt: skip
    """The batches every rollout command runs (one per sim task, with batch ids, resume and locks); exits with
    the reason on a failed batch."""
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.pipeline.flywheel import rollout_report
    from veritas_core.steering.batch import BatchError

    section = "rollout" if purpose == "collect" else "evaluate"
    if episodes is not None:
        experiment = experiment.model_copy(update={
            section: getattr(experiment, section).model_copy(update={"episodes_per_task": episodes})})  # fmt: skip
    ckpt = Path(checkpoint or resolve_checkpoint(experiment))
    root = experiment.data_root
    if condition == "steered":
        condition = _with_learned_model(experiment, ckpt)

    try:
        with _progress(quiet) as progress:
            return rollout_report(experiment, str(ckpt), purpose=purpose, condition=condition, root=root,
                                  round_k=round_, workers=experiment.rollout.workers if workers is None else workers,
                                  repeat=repeat, on_progress=progress)  # fmt: skip
    except (BatchError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None


def _with_learned_model(experiment, checkpoint: Path) -> str:
    """The config's steering; for a learned verifier given no model, with the newest one a lineage of the data root
    steered this checkpoint with, else one trained on the labels the store holds for it (said on stderr), or an
    exit before any episode naming the command that makes one."""
    from veritas_core.pipeline.flywheel import learned_from_store
    from veritas_core.pipeline.lineage import latest_learned_model
    from veritas_core.pipeline.versions import checkpoint_id
    from veritas_core.verifiers.base import verifier_class

    name = experiment.verifier.name
    if not verifier_class(name).learned or "model" in experiment.verifier.params:
        return "steered"
    found = latest_learned_model(experiment.data_root, name, checkpoint)
    if found is None:
        trained = learned_from_store(experiment, checkpoint, experiment.data_root)
        if trained is not None:
            typer.echo(f"{name}: no lineage steered {checkpoint_id(checkpoint)} with one; trained {trained['model']} "
                       f"on the {trained['episodes']} collection episodes the store holds for it "
                       f"({len(trained['batches'])} batches)", err=True)  # fmt: skip
            return str(Condition.of("steered", model=trained["model"]))
        typer.echo(f"error: the {name} verifier is learned and no model in {experiment.data_root} was trained for "
                   f"{checkpoint_id(checkpoint)}, nor does its store hold the labels to train one: `veritas flywheel "
                   f"-c CONFIG --until 1` makes both (round 1's), or name one with --set "
                   f"verifier.params.model=learned/{name}-<id>.pt", err=True)  # fmt: skip
        raise typer.Exit(1)
    # on stderr, whatever quiet says: a --json reader's stdout stays JSON, and which model steered is never silent
    typer.echo(f"{name}: model {found['model']} (lineage {found['lineage']}, round {found['round']}, the newest "
               f"that steered {checkpoint_id(checkpoint)})", err=True)  # fmt: skip
    return str(Condition.of("steered", model=found["model"]))


def _print_rollout(report: dict, title: str) -> None:
    table = Table(title=title)
    for column in ("task", "success [95% CI]"):
        table.add_column(column)
    for task, r in report["tasks"].items():
        table.add_row(task, f"{r['successes']}/{r['trials']} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}]")
    _show(table)
    typer.echo(f"store {report['store']} version {report['store_version']} "
               f"({report['ran']} episodes run, {report['resumed']} already there)")  # fmt: skip


EpisodesOption = Annotated[int | None, typer.Option("--episodes", help="per task (default: the config's)")]
RepeatOption = Annotated[int, typer.Option(help="the same layouts with the k-th set of sampling seeds")]
RoundOption = Annotated[int, typer.Option("--round", help="flywheel round (collection: its layouts)")]
WorkersOption = Annotated[int | None, typer.Option(help="spawned rollout processes (default: rollout.workers)")]
CheckpointOption = Annotated[Path | None, typer.Option(help="a LeRobot pretrained_model folder (default: config's)")]
PlainOption = Annotated[
    bool,
    typer.Option(
        "--plain",
        help="the plain policy (one sample, no verifier): the episodes "
        "a flywheel round's unsteered condition runs, which `veritas experiment "
        "compare-checkpoints` pairs",
    ),
]


@app.command()
def rollout(
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: CheckpointOption = None,
    episodes_per_task: EpisodesOption = None,
    evaluation: Annotated[
        bool, typer.Option(help="the evaluation layouts (fixed, then evaluate.seed) instead")
    ] = False,
    repeat: RepeatOption = 0,
    round_: RoundOption = 0,
    workers: WorkersOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Steered rollouts (Best-of-N with the config's verifier) into the episode store, with MCAP logs: success
    per task with 95% CIs and the store version. A batch already in the store is not run again.

    A learned verifier given no model (verifier.params.model) steers with the newest one a lineage of the data root
    steered that checkpoint with, else one trained on the labels the store holds for it, named on stderr; with
    neither, it exits before any episode, naming the command that makes one."""
    _run_and_print(config, set_, checkpoint, "eval" if evaluation else "collect", "steered", episodes_per_task,
                   round_, repeat, workers, json_out)  # fmt: skip


def _run_and_print(config, set_, checkpoint, purpose: str, condition: str, episodes: int | None, round_: int,
                   repeat: int, workers: int | None, json_out: bool) -> None:  # fmt: skip
    """`rollout` and `eval`: the batches, then their JSON or their table."""
    experiment = _load_or_exit(config, set_)
    report = _rollout_batches(experiment, checkpoint, purpose=purpose, condition=condition, episodes=episodes,
                              round_=round_, repeat=repeat, workers=workers, quiet=json_out)  # fmt: skip
    if json_out:
        _print_json(report)
        return
    steering = ("the plain policy (one sample a decision)" if condition == "base" else
                f"{report['verifier']} steering, N={report['n']}, H_exec={report['exec_horizon']}")  # fmt: skip
    _print_rollout(report, f"{steering}: success at the final step")


@app.command("eval")
def evaluate(
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: CheckpointOption = None,
    episodes_per_task: EpisodesOption = None,
    repeat: RepeatOption = 0,
    workers: WorkersOption = None,
    plain: PlainOption = False,
    json_out: JsonFlag = False,
) -> None:
    """Evaluate (checkpoint, the config's verifier, N, H) on the fixed evaluation layouts (the 24 fixed
    configurations, then evaluate.seed, disjoint from collection seeds) into the store as split "eval".

    A learned verifier given no model (verifier.params.model) steers with the newest one a lineage of the data root
    steered that checkpoint with, else one trained on the labels the store holds for it, named on stderr; with
    neither, it exits before any episode, naming the command that makes one."""
    _run_and_print(config, set_, checkpoint, "eval", "base" if plain else "steered", episodes_per_task, 0, repeat,
                   workers, json_out)  # fmt: skip


@app.command()
def spread(
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: CheckpointOption = None,
    episodes_per_task: EpisodesOption = None,
    n_samples: Annotated[int, typer.Option(help="chunks sampled per decision (only the first is executed)")] = 8,
    workers: WorkersOption = None,
    json_out: JsonFlag = False,
) -> None:
    """The plain policy on the evaluation layouts, sampling N chunks per decision and executing the first (the
    first of N draws is the plain policy's draw): success per task with 95% CIs, and the spread of the N."""
    import numpy as np

    from veritas_core.data.store import EpisodeStore, batch_rows
    from veritas_core.steering.specs import candidate_spread

    experiment = _load_or_exit(config, set_)
    plain_of_n = str(Condition.of("first_sample", n=n_samples))  # draws N, executes the plain policy's own
    report = _rollout_batches(experiment, checkpoint, purpose="eval", condition=plain_of_n,
                              episodes=episodes_per_task, round_=0, repeat=0, workers=workers,
                              quiet=json_out)  # fmt: skip
    store = EpisodeStore(report["store"])
    for task, batch_id in report["batches"].items():
        rows = batch_rows(store, [batch_id])
        spreads = candidate_spread(store, [r["episode_id"] for r in rows])
        endpoint = [s["endpoint_spread_m"] for s in spreads.values() if s["endpoint_spread_m"] is not None]
        gripper = [s["gripper_disagreement"] for s in spreads.values() if s["gripper_disagreement"] is not None]
        report["tasks"][task] |= {
            "grasped": float(np.mean([r["grasped"] for r in rows])),
            "moved_wrong_obj": float(np.mean([r["moved_wrong_obj"] for r in rows])),
            "endpoint_spread_cm_median": float(np.median(endpoint) * 100) if endpoint else None,
            "gripper_disagreement_mean": float(np.mean(gripper)) if gripper else None,
        }  # fmt: skip
    if json_out:
        _print_json(report)
        return
    table = Table(title=f"plain policy, {n_samples} samples per decision, noise scale "
                        f"{experiment.generator.noise_scale}: success at the final step")  # fmt: skip
    for column in ("task", "success [95% CI]", "grasped", "wrong object", "endpoint spread (cm)", "gripper split"):
        table.add_column(column)
    for task, r in report["tasks"].items():
        endpoint = "-" if r["endpoint_spread_cm_median"] is None else f"{r['endpoint_spread_cm_median']:.2f}"
        split = "-" if r["gripper_disagreement_mean"] is None else f"{r['gripper_disagreement_mean']:.2f}"
        table.add_row(task, f"{r['successes']}/{r['trials']} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}]",
                      f"{r['grasped']:.2f}", f"{r['moved_wrong_obj']:.2f}", endpoint, split)  # fmt: skip
    _show(table)
    typer.echo(f"checkpoint {report['checkpoint']}")


@app.command()
def plan(
    task: Annotated[str, typer.Option(help="suite task, e.g. carrot_on_plate")] = "carrot_on_plate",
    seed: Annotated[int | None, typer.Option(help="random layout seed (default: fixed layout 0)")] = None,
    planner: Annotated[str, typer.Option(help="offline (stand-in for a VLM) or openai (an OpenAI-compatible VLM)")] = (
        "offline"
    ),
    base_url: Annotated[str | None, typer.Option(help="VLM endpoint, e.g. http://127.0.0.1:8000/v1")] = None,
    model: Annotated[str | None, typer.Option(help="VLM model name")] = None,
    api_key_env: Annotated[str, typer.Option(help="environment variable holding the key")] = "VERITAS_VLM_API_KEY",
    extended: Annotated[bool, typer.Option(help="ask the VLM for gripper events and heights too")] = False,
    image_size: Annotated[int, typer.Option(help="verifier camera side, pixels")] = 128,
    out: Annotated[Path | None, typer.Option(help="overlay PNG (default: <data root>/plans/...)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Render a task's first frame, plan its trace, print the validated plan and write the overlay PNG.

    Exits 1 with the typed reason when the planner's reply is rejected: check a new VLM endpoint with this
    before spending a night of rollouts on it."""
    from pydantic import ValidationError

    from veritas_core.config import PlannerConfig
    from veritas_core.envs.registry import make_env
    from veritas_core.planning.overlay import save_overlay
    from veritas_core.planning.planners import PlanningFrame, make_planner
    from veritas_core.planning.trace import PlanRejected
    from veritas_core.planning.vlm_client import VLMError
    from veritas_core.runtime_env import data_root

    try:
        settings = PlannerConfig(kind=planner, base_url=base_url, model=model, api_key_env=api_key_env,
                                 extended_prompt=extended)  # fmt: skip
    except ValidationError as exc:
        typer.echo(f"error: {exc.errors()[0]['msg']}", err=True)
        raise typer.Exit(2) from None
    env = make_env(task, image_size=image_size)
    obs = env.reset(layout=0) if seed is None else env.reset(seed=seed)
    frame = PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos)
    env.close()
    try:
        result = make_planner(settings, cache_dir=data_root() / "vlm_cache").plan(frame)
    except (PlanRejected, VLMError) as exc:
        if json_out:
            _print_json({"ok": False, "error": type(exc).__name__, "reason": str(exc)})
        else:
            typer.echo(f"{type(exc).__name__}: {exc}", err=True)
        raise typer.Exit(1) from None
    where = "fixed-0" if seed is None else f"seed-{seed}"
    path = out or data_root() / "plans" / f"{task}-{where}-{planner}.png"
    save_overlay(path, frame.rgb, result)
    payload = {"ok": True, "overlay": str(path), **result.to_dict()}
    if json_out:
        _print_json(payload)
        return
    label = " (stand-in for a VLM)" if result.stand_in else ""
    typer.echo(f"{result.planner}{label}: {result.instruction!r}")
    for o in result.objects:
        typer.echo(f"  {o.role:<7} {o.name:<12} box {tuple(round(b) for b in o.box)}")
    for k, w in enumerate(result.trace.waypoints):
        extra = "".join([f" gripper={w.gripper}" if w.gripper else "", f" z={w.height_m}m" if w.height_m else ""])
        typer.echo(f"  w{k}: uv=({w.uv[0]:.1f}, {w.uv[1]:.1f}) tol={w.tol_px:.1f}px hold={w.min_hold} "
                   f"skip={w.skippable}{extra}")  # fmt: skip
    for r in result.trace.repairs:
        typer.echo(f"  repaired: {r}")
    typer.echo(f"overlay {path}")
