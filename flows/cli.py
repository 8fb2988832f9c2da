"""The `veritas` command line.

The project environment (project-local homes, MUJOCO_GL, offline hub) is applied before anything heavy is imported;
commands import what they need inside their body so that `veritas --help` stays fast.
"""

from __future__ import annotations

from veritas_core.runtime_env import apply_project_env

apply_project_env()

import contextlib  # noqa: E402 - the environment above must be in place before any further import
import json  # noqa: E402
import sys  # noqa: E402
from enum import Enum  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated  # noqa: E402

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

app = typer.Typer(
    name="veritas",
    help="VERITAS flywheel: steer a generative policy with a verifier, keep verified successes, fine-tune, repeat.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect and validate experiment configs.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks: speed and memory, medians over repeats.", no_args_is_help=True)
app.add_typer(config_app, name="config")
sim_app = typer.Typer(help="The embedded MuJoCo tabletop suite: expert check, contact sheets.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(sim_app, name="sim")

console = Console(soft_wrap=True)

JsonFlag = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")]
ConfigPath = Annotated[Path, typer.Option("--config", "-c", help="Experiment YAML file (see configs/).")]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config key, e.g. --set steer.n=8 (repeatable)."),
]

STATUS_STYLE = {"ok": "[green]ok[/green]", "warn": "[yellow]warn[/yellow]", "fail": "[red]FAIL[/red]"}


def _print_table(title: str, columns: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    table = Table(title=title)
    for column in columns:
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    _show(table)


def markdown_table(table: Table) -> str:
    """A rich table as plain Markdown (title line, header, rows): what a log file or a pipe should receive."""
    from rich.text import Text

    def plain(cell) -> str:  # markup such as [green]ok[/green] is for terminals
        return Text.from_markup(cell).plain if isinstance(cell, str) else str(cell)

    columns = table.columns
    header = "| " + " | ".join(plain(c.header) for c in columns) + " |"
    cells = [[plain(cell) for cell in c.cells] for c in columns]
    rows = ["| " + " | ".join(col[i] for col in cells) + " |" for i in range(table.row_count)]
    title = [f"{table.title}", ""] if table.title else []
    return "\n".join([*title, header, "|" + "---|" * len(columns), *rows]) + "\n"


@contextlib.contextmanager
def _progress(quiet: bool = False):
    """The OnProgress a command hands to the library (veritas_core.progress): a rich bar per count (demonstrations,
    lerobot-train steps, episodes) with done/total and time left on a terminal, one line per tenth on stderr
    otherwise, nothing when quiet (--json)."""
    from veritas_core.progress import Milestones

    if quiet:
        yield None
        return
    err = Console(stderr=True)
    if not err.is_terminal:
        yield Milestones(lambda line: typer.echo(f"  {line}", err=True))
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bars: dict[str, int] = {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err, transient=False) as shown:  # fmt: skip

        def update(what: str, done: int, total: int) -> None:
            if what not in bars:
                bars[what] = shown.add_task(what, total=total)
            shown.update(bars[what], completed=done, total=total)

        yield update


def _show(table: Table) -> None:
    """Boxes on a terminal (rich wraps them to its width); plain Markdown when output goes to a file or a pipe."""
    if console.is_terminal:
        _show(table)
    else:
        sys.stdout.write(markdown_table(table))


def _timing_cells(s: dict, digits: int) -> tuple[str, str]:
    """(median, q1-q3) in ms of a `benchmarks.stats.summarize_seconds` summary."""
    return f"{s['median_ms']:.{digits}f}", f"{s['q1_ms']:.{digits}f}-{s['q3_ms']:.{digits}f}"


def _print_json(payload: object) -> None:
    sys.stdout.write(json.dumps(payload, indent=2, default=str) + "\n")


def _load_or_exit(config: Path, overrides: list[str] | None):
    from veritas_core.config import ConfigError, load_config

    try:
        return load_config(config, overrides or [])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def doctor(json_out: JsonFlag = False) -> None:
    """Check the environment: Python, torch threads, MuJoCo rendering, LeRobot, Prefect home, disk."""
    from veritas_core.doctor import run_checks

    checks = run_checks()
    failed = [c for c in checks if c.status == "fail"]
    if json_out:
        _print_json({"ok": not failed, "checks": [c.to_dict() for c in checks]})
    else:
        table = Table(title="veritas doctor")
        for column in ("check", "status", "detail", "how to fix"):
            table.add_column(column, overflow="fold")
        for c in checks:
            table.add_row(c.name, STATUS_STYLE[c.status], c.detail, c.fix)
        _show(table)
    if failed:
        raise typer.Exit(1)


@config_app.command("show")
def config_show(config: ConfigPath, set_: SetOption = None, json_out: JsonFlag = False) -> None:
    """Validate a config, apply overrides, and print the resolved experiment with its content hash."""
    import yaml

    from veritas_core.config import config_hash

    experiment = _load_or_exit(config, set_)
    resolved = experiment.model_dump(mode="json")
    if json_out:
        _print_json({"config_hash": config_hash(experiment), "config": resolved})
    else:
        typer.echo(f"# {config} (config hash {config_hash(experiment)})")
        typer.echo(yaml.safe_dump(resolved, sort_keys=False, width=1000).rstrip())


@bench_app.command("render")
def bench_render(
    size: Annotated[int, typer.Option(help="square frame side, pixels")] = 128,
    frames: Annotated[int, typer.Option(help="frames per round and condition")] = 50,
    rounds: Annotated[int, typer.Option(help="alternating rounds of the two conditions")] = 3,
    json_out: JsonFlag = False,
) -> None:
    """Offscreen MuJoCo frame time without and with shadows, measured side by side."""
    from benchmarks import render

    result = render.run(size=size, frames=frames, rounds=rounds)
    if json_out:
        _print_json(result)
        return
    rows = [(name, *_timing_cells(result[name], 2), str(result[name]["n"])) for name in ("no_shadows", "shadows")]
    _print_table(f"MuJoCo offscreen render, {size}x{size}, MUJOCO_GL={result['backend']}",
                 ("condition", "median ms", "q1-q3 ms", "frames"), rows)  # fmt: skip
    console.print(f"shadows cost {result['shadow_cost_ratio']:.1f}x per frame")


@bench_app.command("sim")
def bench_sim(
    task: Annotated[str, typer.Option(help="suite task to step")] = "carrot_on_plate",
    block_steps: Annotated[int, typer.Option(help="control steps per timed block")] = 30,
    blocks: Annotated[int, typer.Option(help="timed blocks per worker")] = 8,
    spawn_wait: Annotated[float, typer.Option(help="seconds for workers to start before timing begins")] = 8.0,
    json_out: JsonFlag = False,
) -> None:
    """Control steps per second with and without rendering, in 1 and 2 spawned workers, and the scaling ratio."""
    from benchmarks import sim

    result = sim.run(task=task, block_steps=block_steps, blocks=blocks, spawn_wait_s=spawn_wait)
    if json_out:
        _print_json(result)
        return
    rows = [(key, f"{result[key]['workers_1']['steps_per_s']:.0f}", f"{result[key]['workers_2']['steps_per_s']:.0f}",
             f"{result[key]['scaling_2_over_1']:.2f}") for key in ("no_render", "render")]  # fmt: skip
    _print_table(f"tabletop sim, {task}, expert actions",
                 ("rendering", "1 worker steps/s", "2 workers steps/s", "scaling 2/1"), rows)  # fmt: skip


@bench_app.command("generator")
def bench_generator(
    config: Annotated[Path, typer.Option("--config", "-c", help="experiment whose generator to time")] = Path(
        "configs/quickstart.yaml"
    ),
    checkpoint: Annotated[
        Path | None, typer.Option(help="a LeRobot pretrained_model folder (default: config's)")
    ] = None,
    rounds: Annotated[int, typer.Option(help="interleaved rounds over N = 1, 8, 32")] = 15,
    json_out: JsonFlag = False,
) -> None:
    """Sampling latency for N = 1, 8 and 32 chunks in one batched call, and the ratio N=8 / N=1."""
    from benchmarks import generator
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(config, None)
    ckpt = checkpoint or resolve_checkpoint(experiment)
    result = generator.run(str(ckpt), rounds=rounds, device=experiment.generator.device)
    if json_out:
        _print_json(result)
        return
    rows = [(key.removeprefix("n_"), *_timing_cells(s, 1)) for key, s in result["latency"].items()]
    _print_table(f"generator sampling, {result['parameters'] / 1e6:.2f} M params, H={result['chunk_length']}",
                 ("N", "median ms", "q1-q3 ms"), rows)  # fmt: skip
    typer.echo(f"N=8 / N=1: {result['ratio_n8_over_n1']:.2f}x   N=32 / N=1: {result['ratio_n32_over_n1']:.2f}x")


@bench_app.command("verifier")
def bench_verifier(
    rounds: Annotated[int, typer.Option(help="interleaved rounds")] = 50,
    json_out: JsonFlag = False,
) -> None:
    """Verifier scoring latency: VERITAS at N = 5, 64, 1024 (H = 8, 10 waypoints) and every verifier at N = 8."""
    from benchmarks import verifier

    result = verifier.run(rounds=rounds)
    if json_out:
        _print_json(result)
        return
    rows = [("veritas", key.removeprefix("n_"), *_timing_cells(s, 3)) for key, s in result["veritas"].items()]
    rows += [(name, "8", *_timing_cells(s, 3)) for name, s in result["all_at_n8"].items()]
    _print_table(f"verifier scoring, H={result['horizon']}, {result['waypoints']} waypoints",
                 ("verifier", "N", "median ms", "q1-q3 ms"), rows)  # fmt: skip
    verdict = "meets" if result["veritas_n1024_meets_goal"] else "misses"
    typer.echo(f"VERITAS at N=1024 {verdict} the 0.5 ms goal")


@bench_app.command("steer")
def bench_steer(
    config: Annotated[Path, typer.Option("--config", "-c", help="experiment whose generator to run")] = Path(
        "configs/quickstart.yaml"
    ),
    checkpoint: Annotated[Path | None, typer.Option(help="a LeRobot pretrained_model folder")] = None,
    episodes: Annotated[int, typer.Option(help="episodes per condition")] = 8,
    verifier: Annotated[
        str, typer.Option(help="what steers the N = 8 runs, NAME[:k=v,...] (e.g. foresight:model=learned/X.pt)")
    ] = "veritas",
    json_out: JsonFlag = False,
) -> None:
    """Effective control rate (env steps/s, everything included) at N = 1 (the plain policy) and N = 8 (steered
    by --verifier), with 1 and 2 workers."""
    from benchmarks import steer
    from veritas_core.flywheel import parse_condition
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(config, None)
    ckpt = checkpoint or resolve_checkpoint(experiment)
    name, params = parse_condition(verifier)
    root = str(experiment.data_root)
    result = steer.run(str(ckpt), episodes=episodes, verifier=name, params=params, data_root=root)
    if json_out:
        _print_json(result)
        return
    rows = [(str(r["n"]), str(r["workers"]), str(r["episodes"]), f"{r['steps_per_s']:.1f}",
             f"{r['in_episode_steps_per_s_per_worker']:.1f}") for key, r in result["results"].items()
            if "ratio" not in key]  # fmt: skip
    _print_table("steered rollouts, effective control rate",
                 ("N", "workers", "episodes", "env steps/s (wall, start-up included)", "in-episode steps/s/worker"),
                 rows)  # fmt: skip


@bench_app.command("store")
def bench_store(
    commits: Annotated[int, typer.Option(help="store commits of the synthetic store")] = 100,
    frame_kb: Annotated[int, typer.Option(help="bytes per camera frame, KiB")] = 20,
    wanted: Annotated[int, typer.Option(help="episodes whose steps are read")] = 30,
    rounds: Annotated[int, typer.Option(help="alternating rounds of the two reads")] = 3,
    json_out: JsonFlag = False,
) -> None:
    """Peak memory and time to read a few episodes' steps: filtered scan against the whole table, side by side."""
    from benchmarks import store

    result = store.run(commits=commits, frame_kb=frame_kb, wanted=wanted, rounds=rounds)
    if json_out:
        _print_json(result)
        return
    rows = [(name, *_timing_cells(result[name], 0), f"{result[name]['peak_rss_mb']:.0f}")
            for name in ("filtered_scan", "whole_table")]  # fmt: skip
    _print_table(
        f"steps of {result['wanted_episodes']} of {result['store_episodes']} episodes "
        f"({result['frames_mb']:.0f} MB of frames)",
        ("read", "median ms", "q1-q3 ms", "peak RSS MB"),
        rows,
    )
    ratios = f"memory {result['memory_ratio']:.1f}x, time {result['time_ratio']:.1f}x"
    console.print(f"whole table / filtered scan: {ratios}")


@sim_app.command("expert")
def sim_expert(
    seeds: Annotated[int, typer.Option(help="random layouts per task, besides the fixed ones")] = 100,
    fixed: Annotated[int, typer.Option(help="fixed configurations per task (the first N of 24)")] = 24,
    noise: Annotated[float, typer.Option(help="expert noise scale (0 = clean)")] = 0.0,
    workers: Annotated[int, typer.Option(help="spawned worker processes")] = 2,
    corpus: Annotated[bool, typer.Option(help="the 17 pretraining-corpus pairs, styled operators")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Scripted-expert success per task on the 24 fixed configurations and on random seeds, with 95% CIs."""
    from veritas_core.envs.expert_episodes import expert_success_report

    report = expert_success_report(seeds=seeds, noise=noise, workers=workers, fixed=fixed, corpus=corpus)
    if json_out:
        _print_json(report)
        return
    table = Table(title=f"scripted expert, noise {noise}: success at the final step (95% Clopper-Pearson)")
    for column in ("task", f"{fixed} fixed", f"{seeds} random", "failures"):
        table.add_column(column)
    for name, entry in report["tasks"].items():
        cells = []
        for split in ("fixed", "random"):
            r = entry[split]
            cells.append(
                "-" if r is None else f"{r['successes']}/{r['trials']} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}]"
            )
        failures = entry["fixed_failures"] + entry["random_failures"]
        table.add_row(name, *cells, "; ".join(f"{label}: {reason or 'not placed'}" for label, reason in failures[:3]))
    _show(table)


@sim_app.command("calibration")
def sim_calibration(
    size: Annotated[int, typer.Option(help="camera image side, pixels")] = 128,
    json_out: JsonFlag = False,
) -> None:
    """Projection error of the camera model against rendered markers at 27 workspace points, in pixels."""
    from veritas_core.envs.calibration import calibration_report

    report = calibration_report(image_size=size)
    if json_out:
        _print_json(report)
        return
    console.print(
        f"camera model vs rendered markers at {size}x{size}, {report['points']} points: "
        f"mean {report['mean_px']:.2f} px, median {report['median_px']:.2f} px, max {report['max_px']:.2f} px"
    )


@sim_app.command("contact-sheet")
def sim_contact_sheet(
    out: Annotated[Path | None, typer.Option(help="output folder (default: <data root>/contact_sheets)")] = None,
    layout: Annotated[int, typer.Option(help="fixed configuration to show")] = 0,
    size: Annotated[int, typer.Option(help="camera image side, pixels")] = 128,
    json_out: JsonFlag = False,
) -> None:
    """Write one PNG per task: frames of a scripted-expert episode with the projected end-effector trail."""
    from veritas_core.envs.contact_sheet import contact_sheet
    from veritas_core.envs.tabletop.tasks import TASKS
    from veritas_core.runtime_env import data_root

    folder = out or data_root() / "contact_sheets"
    written = [contact_sheet(task, folder / f"{task}.png", layout=layout, image_size=size) for task in TASKS]
    if json_out:
        _print_json(written)
        return
    for sheet in written:
        console.print(f"{sheet['path']}  (expert {'succeeded' if sheet['success'] else 'FAILED'})", highlight=False)


@app.command()
def pretrain(
    config: ConfigPath,
    set_: SetOption = None,
    workers: Annotated[int, typer.Option(help="spawned processes collecting demonstrations")] = 2,
    json_out: JsonFlag = False,
) -> None:
    """Pretrain the embedded base policy: expert demos -> LeRobot dataset -> lerobot-train (reused if done)."""
    from veritas_core.generators.pretrain import pretrain as run_pretrain

    experiment = _load_or_exit(config, set_)
    with _progress(json_out) as progress:
        result = run_pretrain(experiment, workers=workers, on_progress=progress)
    payload = {"checkpoint": str(result.checkpoint), "dataset": str(result.dataset), "pretrain_id": result.pretrain_id,
               "reused": result.reused, "seconds": result.seconds}  # fmt: skip
    if json_out:
        _print_json(payload)
        return
    verb = "reused" if result.reused else f"trained in {result.seconds:.0f} s"
    typer.echo(f"checkpoint {result.checkpoint} ({verb})\ndemonstrations {result.dataset}")


def _rollout_batches(experiment, checkpoint: Path | None, *, purpose: str, condition: str, episodes: int | None,
                     round_: int, repeat: int, workers: int | None, quiet: bool) -> dict:  # fmt: skip
    """The batches every rollout command runs (one per sim task, with batch ids, resume and locks); exits with
    the reason on a failed batch."""
    from veritas_core.batch import BatchError
    from veritas_core.flywheel import rollout_report
    from veritas_core.generators import resolve_checkpoint

    section = "rollout" if purpose == "collect" else "evaluate"
    if episodes is not None:
        experiment = experiment.model_copy(update={
            section: getattr(experiment, section).model_copy(update={"episodes_per_task": episodes})})  # fmt: skip
    ckpt = Path(checkpoint or resolve_checkpoint(experiment))
    root = experiment.data_root

    try:
        with _progress(quiet) as progress:
            return rollout_report(experiment, str(ckpt), purpose=purpose, condition=condition, root=root,
                                  round_k=round_, workers=experiment.rollout.workers if workers is None else workers,
                                  repeat=repeat, on_progress=progress)  # fmt: skip
    except (BatchError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None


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
    per task with 95% CIs and the store version. A batch already in the store is not run again."""
    experiment = _load_or_exit(config, set_)
    report = _rollout_batches(experiment, checkpoint, purpose="eval" if evaluation else "collect",
                              condition="steered", episodes=episodes_per_task, round_=round_, repeat=repeat,
                              workers=workers, quiet=json_out)  # fmt: skip
    if json_out:
        _print_json(report)
        return
    _print_rollout(report, f"{report['verifier']} steering, N={report['n']}, H_exec={report['exec_horizon']}: "
                           "success at the final step")  # fmt: skip


@app.command("eval")
def evaluate(
    config: ConfigPath,
    set_: SetOption = None,
    checkpoint: CheckpointOption = None,
    episodes_per_task: EpisodesOption = None,
    repeat: RepeatOption = 0,
    workers: WorkersOption = None,
    json_out: JsonFlag = False,
) -> None:
    """Evaluate (checkpoint, the config's verifier, N, H) on the fixed evaluation layouts (the 24 fixed
    configurations, then evaluate.seed, disjoint from collection seeds) into the store as split "eval"."""
    rollout(config, set_, checkpoint, episodes_per_task, evaluation=True, repeat=repeat, workers=workers,
            json_out=json_out)  # fmt: skip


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

    from veritas_core.flywheel import batch_rows
    from veritas_core.rollout import candidate_spread
    from veritas_core.store import EpisodeStore

    experiment = _load_or_exit(config, set_)
    report = _rollout_batches(experiment, checkpoint, purpose="eval", condition=f"first_sample:n={n_samples}",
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


store_app = typer.Typer(help="The episode store: is it whole, and what is safe to repair.", no_args_is_help=True)
app.add_typer(store_app, name="store")


@store_app.command("check")
def store_check(
    store: Annotated[Path | None, typer.Option(help="episode store folder (default: <data root>/store)")] = None,
    repair: Annotated[bool, typer.Option(help="restore a damaged table to its last intact version")] = False,
    quick: Annotated[bool, typer.Option(help="open the latest version only (what a flywheel runs first)")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Check every Delta version, Parquet footer, episode's steps and MCAP file of a store; exit 1 naming each
    damaged file or row. --repair does only what is safe and says what it did."""
    from veritas_core.runtime_env import data_root
    from veritas_core.store_check import check_store, repair_store

    root = store or data_root() / "store"
    if not (root / "episodes").is_dir():
        typer.echo(f"error: no episode store at {root}", err=True)
        raise typer.Exit(1)
    report = repair_store(root) if repair else check_store(root, every_version=not quick)
    if json_out:
        _print_json(report.to_dict())
    else:
        typer.echo(f"store {root}: {report.episodes} episodes, versions {report.versions}, "
                   f"{report.files_checked} Parquet files checked")  # fmt: skip
        for finding in report.findings:
            fix = f" -> {finding.fix}" if finding.fix else ""
            typer.echo(f"  {finding.severity}: {finding.kind}: {finding.where}: {finding.detail}{fix}")
        for action in report.repaired:
            typer.echo(f"  repaired: {action}")
        typer.echo("ok" if report.ok else f"DAMAGED: {len(report.errors())} problems")
    raise typer.Exit(0 if report.ok else 1)


export_app = typer.Typer(help="Materialise selections of the episode store for other tools.", no_args_is_help=True)
app.add_typer(export_app, name="export")


@export_app.command("lerobot")
def export_lerobot_command(
    config: ConfigPath,
    set_: SetOption = None,
    store: Annotated[Path | None, typer.Option(help="episode store folder (default: <data root>/store)")] = None,
    rule: Annotated[str, typer.Option(help="sim_success, verifier_complete, vlm_judge or all")] = "sim_success",
    round_: Annotated[list[int] | None, typer.Option("--round", help="rounds to include (repeatable)")] = None,
    task: Annotated[list[str] | None, typer.Option(help="tasks to include (repeatable)")] = None,
    split: Annotated[str | None, typer.Option(help="split to include")] = None,
    version: Annotated[int | None, typer.Option(help="store version to read (default: latest)")] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="checkpoint whose encoder defines the features")] = None,
    out: Annotated[Path | None, typer.Option(help="data root for the dataset (default: the config's)")] = None,
    images: Annotated[str, typer.Option(help="camera frames: none, image (PNG in Parquet) or video (MP4)")] = "none",
    json_out: JsonFlag = False,
) -> None:
    """A store selection -> a finalized LeRobot v3 dataset named by the selection hash (reused when complete)."""
    from veritas_core.export import ExportError, export_lerobot
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.selection import select_episodes
    from veritas_core.store import EpisodeStore

    experiment = _load_or_exit(config, set_)
    root = Path(out or experiment.data_root)
    episode_store = EpisodeStore(store or root / "store")
    selection = select_episodes(episode_store, rule=rule, version=version, rounds=round_, tasks=task, split=split)
    encoder = FeatureEncoder.load(checkpoint or resolve_checkpoint(experiment))
    try:
        path = export_lerobot(episode_store, selection, encoder, root, images=images,
                              actions=experiment.flywheel.action_labels)  # fmt: skip
    except ExportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    payload = {"dataset": str(path), "repo_id": f"local/{path.name}", "selection_id": selection.selection_id,
               "episodes": len(selection.episode_ids), "store_version": selection.store_version}  # fmt: skip
    if json_out:
        _print_json(payload)
        return
    typer.echo(f"{payload['episodes']} episodes (selection {selection.selection_id}) -> {path}")


@app.command()
def finetune(
    config: ConfigPath,
    dataset: Annotated[Path, typer.Option(help="an exported LeRobot dataset (veritas export lerobot)")],
    set_: SetOption = None,
    checkpoint: Annotated[Path | None, typer.Option(help="the checkpoint to fine-tune (default: config's)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """BC fine-tuning with the real lerobot-train from a checkpoint on D_auto (finetune.steps, finetune.lr);
    keeps the base checkpoint's normalisation statistics; records the lineage."""
    from veritas_core.finetune import FinetuneInputError
    from veritas_core.flywheel import finetune as flywheel_finetune
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(config, set_)
    f = experiment.finetune
    base = Path(checkpoint or resolve_checkpoint(experiment))
    root = experiment.data_root
    if f.mix_pretrain_fraction > 0:
        from veritas_core.export import ExportError, mix_with_pretraining
        from veritas_core.flywheel import pretraining_dataset

        try:
            dataset = mix_with_pretraining(dataset, pretraining_dataset(experiment, base), f.mix_pretrain_fraction,
                                           root, seed=experiment.seed)  # fmt: skip
        except (ExportError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
    try:
        with _progress(json_out) as progress:
            model = flywheel_finetune(experiment, str(base), str(dataset), root, on_progress=progress)["checkpoint"]
    except FinetuneInputError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if json_out:
        _print_json({"checkpoint": str(model), "parent": str(base), "dataset": str(dataset)})
        return
    typer.echo(f"fine-tuned {base} on {dataset} -> {model}")


@app.command()
def lineage(checkpoint: Annotated[Path, typer.Argument(help="a pretrained_model folder")], json_out: JsonFlag = False):
    """The chain from a checkpoint back to the rollouts and demonstrations that trained it."""
    from veritas_core.finetune import lineage_chain

    chain = lineage_chain(checkpoint)
    if json_out:
        _print_json(chain)
        return
    for depth, link in enumerate(chain):
        pad = "  " * depth
        if link["kind"] == "finetune":
            typer.echo(f"{pad}finetune {link['id']}: {link['steps']} steps at lr {link['lr']} on {link['dataset']}")
            source = f"selection {link['selection_id']} ({link['rule']}, {link['episodes']} episodes)"
            typer.echo(f"{pad}  <- {source} of store {link['store']} version {link['store_version']}, "
                       f"config {link['config_hash']}")  # fmt: skip
        elif link["kind"] == "pretrain":
            typer.echo(f"{pad}pretrain {link['id']} on scripted demonstrations {link['dataset']}")
        else:
            typer.echo(f"{pad}{link}")


experiment_app = typer.Typer(help="Experiments behind the published figures (slow; seeds and CIs reported).",
                             no_args_is_help=True)  # fmt: skip
app.add_typer(experiment_app, name="experiment")


# The paper's experiments (flows/experiments.py EXPERIMENTS has one flow each): a choice, so --help and a typo's
# error list them all.
EXPERIMENT_NAMES = ("verifiers", "n-sweep", "horizon-sweep", "rounds", "data-scaling")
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
    from veritas_core.experiments import steering_experiment
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(config, set_)
    experiment = experiment.model_copy(update={
        "evaluate": experiment.evaluate.model_copy(update={"episodes_per_task": episodes_per_task})})  # fmt: skip
    ckpt = str(checkpoint or resolve_checkpoint(experiment))
    conditions = {}
    for item in verifier or ["veritas=steered"]:
        label, _, condition = item.partition("=")
        conditions[label] = condition or label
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
    from veritas_core.report import replace_results_section
    from veritas_core.results import collect as collect_results
    from veritas_core.results import plot_overall, render_section, write_headline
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


UI_HOST, UI_PORT = "127.0.0.1", 4200


def _prefect_server() -> str | None:
    """The Prefect API to report to: PREFECT_API_URL if set, else the project's server when it is up (`make ui`)
    so that runs appear in its UI; None means Prefect's temporary per-process server (same database, so the runs
    still show in the UI started later). Must run before prefect is imported: it reads the URL at import."""
    import os
    import urllib.request

    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    url = f"http://{UI_HOST}:{UI_PORT}/api"
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=1) as reply:
            if reply.status == 200:
                os.environ["PREFECT_API_URL"] = url
                return url
    except OSError:
        pass
    return None


def _round_rows(report: Path) -> tuple[dict, dict]:
    summary = json.loads((Path(report).parent / "summary.json").read_text())
    return summary, summary["eval"]


def _percent(rate: dict) -> str:
    """'28 [22, 35]': a rate and its 95% interval in percent, narrow enough for four conditions in 80 columns."""
    return f"{rate['rate'] * 100:.0f} [{rate['ci95_low'] * 100:.0f}, {rate['ci95_high'] * 100:.0f}]"


def _print_round(report: str) -> None:
    summary, table = _round_rows(Path(report))
    per_task = summary["eval_episodes_per_task"]
    out = Table(title=f"round {summary['round']}: success % at the final step, 95% CI ({per_task} per task)")
    out.add_column("task")
    for label in table:
        out.add_column(label)
    for task in next(iter(table.values())):
        out.add_row(task, *(_percent(table[label][task]) for label in table))
    _show(out)
    console.print(f"  report      {report}", highlight=False)
    console.print(f"  D_auto      {summary['dataset']['auto']}", highlight=False)
    console.print(f"  checkpoint  {summary['checkpoint_out']}", highlight=False)
    console.print(f"  MCAP logs   {summary['mcap_dir']}", highlight=False)
    console.print(f"  store       {summary['store']} (version {summary['store_version']})", highlight=False)


def _run_flywheel(experiment, command: str = "") -> dict:
    api = _prefect_server()
    from flows.flywheel import flywheel as flywheel_flow

    result = flywheel_flow(experiment.model_dump(mode="json"), command)
    result["prefect_api"] = api
    return result


@app.command()
def flywheel(config: ConfigPath, set_: SetOption = None, json_out: JsonFlag = False) -> None:
    """The flywheel as Prefect flows (Algorithm 1, flywheel.rounds rounds): steered rollouts -> success filter ->
    LeRobot dataset -> BC fine-tune -> evaluation -> report, every step cached across runs."""
    import shlex

    experiment = _load_or_exit(config, set_)
    command = " ".join(
        ["veritas flywheel -c", shlex.quote(str(config)), *(f"--set {shlex.quote(o)}" for o in set_ or [])]
    )
    result = _run_flywheel(experiment, command)
    if json_out:
        _print_json(result)
        return
    for r in result["rounds"]:
        _print_round(r["report"])
    where = result["prefect_api"] or f"`make ui`, then http://{UI_HOST}:{UI_PORT} (runs are in .veritas/prefect)"
    console.print(f"Prefect UI: {where}", highlight=False)


@app.command()
def schedule(
    config: ConfigPath,
    cron: Annotated[str, typer.Option(help='cron schedule, e.g. "0 2 * * *" (every night at 02:00)')],
    set_: SetOption = None,
    name: Annotated[str | None, typer.Option(help="deployment name (default: <config name>-flywheel)")] = None,
) -> None:
    """Serve a deployment of the flywheel on a cron schedule (needs a Prefect server: `make ui`, or
    PREFECT_API_URL). Runs until stopped; each scheduled run is cached like any other."""
    experiment = _load_or_exit(config, set_)
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron)
    except ValueError as exc:
        typer.echo(f"error: --cron {cron!r} is not a valid cron expression: {exc}", err=True)
        raise typer.Exit(2) from None
    if _prefect_server() is None:
        typer.echo(f"error: scheduling needs a running Prefect server; start one with `make ui` "
                   f"(http://{UI_HOST}:{UI_PORT}) or set PREFECT_API_URL", err=True)  # fmt: skip
        raise typer.Exit(1)
    from prefect import serve

    from flows.flywheel import flywheel_deployment

    deployment = flywheel_deployment(experiment, cron, name)
    typer.echo(f"serving deployment flywheel/{deployment.name} on {cron!r}; Ctrl-C stops it")
    serve(deployment)


@app.command()
def ui(port: Annotated[int, typer.Option(help="port on 127.0.0.1")] = UI_PORT) -> None:
    """Start the Prefect server and its UI on 127.0.0.1 with the project's Prefect home (.veritas/prefect)."""
    import os

    prefect = Path(sys.executable).with_name("prefect")
    typer.echo(f"Prefect UI: http://{UI_HOST}:{port} (database in {os.environ['PREFECT_HOME']}). Flows and "
               f"runs: Runs; round tables and reports: Artifacts. Ctrl-C stops it.")  # fmt: skip
    os.execv(str(prefect), [str(prefect), "server", "start", "--host", UI_HOST, "--port", str(port)])


@app.command()
def demo(config: ConfigPath = Path("configs/quickstart.yaml"), set_: SetOption = None) -> None:
    """The main job on the embedded default: check the machine, show the suite, run the flywheel (pretraining
    the base policy on first use), and say where the report, dataset, MCAP logs and UI are."""
    from veritas_core.config import config_hash
    from veritas_core.doctor import run_checks
    from veritas_core.envs.contact_sheet import contact_sheet

    experiment = _load_or_exit(config, set_)
    console.print(f"[bold]veritas demo[/bold]: {config} validated, config hash {config_hash(experiment)}")
    checks = run_checks()
    for c in checks:
        console.print(f"  {STATUS_STYLE[c.status]:<22} {c.name}: {c.detail}", highlight=False)
    if any(c.status == "fail" for c in checks):
        raise typer.Exit(1)
    console.print("\nThe embedded MuJoCo suite, one scripted-expert episode per task (fixed configuration 0):")
    folder = experiment.data_root / "contact_sheets"
    for task in experiment.sim.tasks:
        sheet = contact_sheet(task, folder / f"{task}.png", image_size=experiment.sim.image_size)
        verdict = "success" if sheet["success"] else "FAILED"
        console.print(f"  {task}: expert {verdict} in {sheet['length']} steps -> {sheet['path']}", highlight=False)
    console.print(
        f"\nThe flywheel ({experiment.flywheel.rounds} round(s); the base policy is pretrained on first use, about "
        "11 min here, then reused; planner: offline, a stand-in for the VLM):"
    )
    result = _run_flywheel(experiment)
    for r in result["rounds"]:
        _print_round(r["report"])
    where = result["prefect_api"] or f"run `make ui`, then open http://{UI_HOST}:{UI_PORT}"
    console.print(f"\nPrefect UI: {where} (flow runs: flywheel / round-k; tables and reports: Artifacts)",
                  highlight=False)  # fmt: skip


if __name__ == "__main__":
    app()
