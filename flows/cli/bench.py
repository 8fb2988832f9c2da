"""`veritas bench ...`: speed and memory benchmarks (benchmarks/), medians and ratios measured side by side."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flows.cli.common import (
    JsonFlag,
    _load_or_exit,
    _print_json,
    _print_table,
    _timing_cells,
    bench_app,
    console,
)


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


@bench_app.command("frames")
def bench_frames(
    config: Annotated[Path, typer.Option("--config", "-c", help="experiment whose base policy to evaluate")] = Path(
        "configs/quickstart.yaml"
    ),
    episodes: Annotated[int, typer.Option(help="evaluation episodes per condition and round")] = 6,
    rounds: Annotated[int, typer.Option(help="alternating rounds of the two conditions")] = 3,
    json_out: JsonFlag = False,
) -> None:
    """An evaluation batch rendering every frame against one rendering only its decisions' frames
    (evaluate.frames), side by side in this process: medians, their ratio, and whether the episodes are the same."""
    from benchmarks import frames
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(config, None)
    result = frames.run(str(resolve_checkpoint(experiment)), episodes=episodes, rounds=rounds,
                        exec_horizon=experiment.steer.exec_horizon)  # fmt: skip
    if json_out:
        _print_json(result)
        return
    rows = [(name, f"{result['median_wall_s'][name]:.2f}", " ".join(f"{w:.2f}" for w in result["wall_s"][name]))
            for name in ("every_step", "decisions")]  # fmt: skip
    _print_table(f"evaluation frames, {episodes} episodes of {result['task']}, plain policy",
                 ("frames", "median s", "each round s"), rows)  # fmt: skip
    typer.echo(
        f"decisions / every_step: {result['ratio_decisions_over_every_step']:.2f}x; same episodes: "
        f"{result['same_episodes']}"
    )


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
    checkpoint: Annotated[
        Path | None, typer.Option(help="generator whose N = 8 call is a ratio's unit (default: the quickstart's base)")
    ] = None,
    no_generator: Annotated[bool, typer.Option("--no-generator", help="leave the generator-call ratio out")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Verifier scoring latency: VERITAS at N = 5, 64, 1024 (H = 8, 10 waypoints) and every verifier at N = 8, with
    ratios measured in the same rounds (N = 1024 / N = 5; each verifier over one env step, one generator call)."""
    from benchmarks import verifier

    if checkpoint is None and not no_generator:
        from veritas_core.generators import resolve_checkpoint

        checkpoint = resolve_checkpoint(_load_or_exit(Path("configs/quickstart.yaml"), None))
    result = verifier.run(rounds=rounds, checkpoint=None if no_generator else str(checkpoint))
    if json_out:
        _print_json(result)
        return
    ratios = result["ratios"]
    rows = [("veritas", key.removeprefix("n_"), *_timing_cells(s, 3), "", "") for key, s in result["veritas"].items()]
    rows += [(name, "8", *_timing_cells(s, 3), f"{ratios['n8_over_env_step'][name]:.3g}",
              f"{ratios['n8_over_generator_n8'][name]:.3g}" if "n8_over_generator_n8" in ratios else "-")
             for name, s in result["all_at_n8"].items()]  # fmt: skip
    _print_table(f"verifier scoring, H={result['horizon']}, {result['waypoints']} waypoints",
                 ("verifier", "N", "median ms", "q1-q3 ms", "/ env step", "/ generator N=8 call"), rows)  # fmt: skip
    typer.echo(f"VERITAS N=1024 / N=5: {ratios['veritas_n1024_over_n5']:.2f}x; env step "
               f"{result['env_step']['median_ms']:.2f} ms"
               + (f", generator N=8 call {result['generator_n8']['median_ms']:.1f} ms" if result["generator_n8"]
                  else ""))  # fmt: skip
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
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.steering.condition import Condition, ConditionError

    experiment = _load_or_exit(config, None)
    ckpt = checkpoint or resolve_checkpoint(experiment)
    try:
        parsed = Condition.parse(verifier)
    except ConditionError as exc:
        typer.echo(f"error: --verifier: {exc}", err=True)
        raise typer.Exit(2) from None
    name, params = parsed.name, parsed.verifier_params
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


@bench_app.command("export")
def bench_export(
    store: Annotated[Path | None, typer.Option(help="episode store to export from (default: the data root's)")] = None,
    checkpoint: Annotated[
        Path | None, typer.Option(help="whose encoder computes the features (default: quickstart's)")
    ] = None,
    episodes: Annotated[int, typer.Option(help="episodes exported, drawn at random")] = 8,
    reads: Annotated[int, typer.Option(help="random single-frame reads per dataset")] = 200,
    json_out: JsonFlag = False,
) -> None:
    """What frames cost a LeRobot dataset: no frames, PNG in Parquet, AV1 video; export time, disk per episode,
    one training read, and the ratios to the frameless dataset, measured in one run."""
    from benchmarks import export
    from veritas_core.generators import resolve_checkpoint

    experiment = _load_or_exit(Path("configs/quickstart.yaml"), None)
    result = export.run(str(store or experiment.data_root / "store"), str(checkpoint or resolve_checkpoint(experiment)),
                        episodes=episodes, reads=reads)  # fmt: skip
    if json_out:
        _print_json(result)
        return
    rows = []
    for mode, r in result["modes"].items():
        ratio = result["ratios_over_none"].get(mode)
        against = f"{ratio['export']:.1f}x / {ratio['disk']:.1f}x / {ratio['read']:.1f}x" if ratio else "1x"
        rows.append((mode, f"{r['export_ms_per_frame']:.2f}", f"{r['disk_kb_per_episode']:.0f}",
                     f"{r['read']['median_ms']:.2f}", against))  # fmt: skip
    _print_table(f"{result['modes']['none']['episodes']} episodes, {result['modes']['none']['frames']} frames",
                 ("frames as", "export ms/frame", "disk KB/episode", "one read ms", "export / disk / read vs none"),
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
