"""`veritas store check` and `veritas export lerobot`: the episode store's health and its LeRobot exports."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from flows.cli.common import (
    ConfigPath,
    JsonFlag,
    SetOption,
    _load_or_exit,
    _print_json,
    app,
)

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
    from veritas_core.data.store_check import check_store, repair_store
    from veritas_core.runtime_env import data_root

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


SPLIT_HELP = "train (the collection episodes), eval, test or all: evaluation and test episodes only when asked"


CAMERA_STATE_HELP = (
    "camera, state and action only: no project environment state and no encoder (for ACT, "
    "diffusion or a VLA trained on the camera); needs --images"
)


@export_app.command("lerobot")
def export_lerobot_command(
    config: ConfigPath,
    set_: SetOption = None,
    store: Annotated[Path | None, typer.Option(help="episode store folder (default: <data root>/store)")] = None,
    rule: Annotated[str, typer.Option(help="sim_success, verifier_complete, vlm_judge or all")] = "sim_success",
    round_: Annotated[list[int] | None, typer.Option("--round", help="rounds to include (repeatable)")] = None,
    task: Annotated[list[str] | None, typer.Option(help="tasks to include (repeatable)")] = None,
    split: Annotated[str, typer.Option(help=SPLIT_HELP)] = "train",
    version: Annotated[int | None, typer.Option(help="store version to read (default: latest)")] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="checkpoint whose encoder defines the features")] = None,
    out: Annotated[Path | None, typer.Option(help="data root for the dataset (default: the config's)")] = None,
    images: Annotated[str, typer.Option(help="camera frames: none, image (PNG in Parquet) or video (MP4)")] = "none",
    camera_state: Annotated[bool, typer.Option("--camera-state", help=CAMERA_STATE_HELP)] = False,
    camera_key: Annotated[str, typer.Option(help="the camera's feature name in the dataset")] = (
        "observation.images.front"
    ),
    json_out: JsonFlag = False,
) -> None:
    """A store selection -> a finalized LeRobot v3 dataset named by the selection hash (reused when complete),
    with its card (README.md: features, rate, where its episodes come from, the policy settings that fit). By
    default the collection episodes only: evaluation and test episodes are the layouts a policy is judged on.
    `--camera-state` leaves out the project's environment state: what a policy reading only a camera and
    proprioception trains on, with no encoder file needed anywhere."""
    from veritas_core.data.export import ExportError, export_lerobot
    from veritas_core.data.selection import select_episodes
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.generators.features import FeatureEncoder

    if split not in ("train", "eval", "test", "all"):
        typer.echo(f"error: --split {split!r}: one of train, eval, test, all", err=True)
        raise typer.Exit(2)
    if split != "train":
        typer.echo(f"note: --split {split} exports {'evaluation and test' if split == 'all' else split} episodes: a "
                   "policy trained on them is no longer judged fairly on those layouts", err=True)  # fmt: skip
    experiment = _load_or_exit(config, set_)
    root = Path(out or experiment.data_root)
    episode_store = EpisodeStore(store or root / "store")
    selection = select_episodes(episode_store, rule=rule, version=version, rounds=round_, tasks=task,
                                split=None if split == "all" else split)  # fmt: skip
    encoder = None if camera_state else FeatureEncoder.load(checkpoint or resolve_checkpoint(experiment))
    try:
        path = export_lerobot(episode_store, selection, encoder, root, images=images,
                              actions=experiment.flywheel.action_labels, image_keys=(camera_key,))  # fmt: skip
    except ExportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    card = path / "README.md"
    payload = {"dataset": str(path), "repo_id": f"local/{path.name}", "selection_id": selection.selection_id,
               "episodes": len(selection.episode_ids), "store_version": selection.store_version, "split": split,
               "images": images, "card": str(card) if card.is_file() else None}  # fmt: skip
    if json_out:
        _print_json(payload)
        return
    typer.echo(f"{payload['episodes']} {split} episodes (selection {selection.selection_id}, images {images}) -> {path}"
               + (f"\ncard: {card}" if card.is_file() else ""))  # fmt: skip
