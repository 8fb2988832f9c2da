"""`veritas pretrain`, `finetune`, `blend`, `lineage`: the generator's checkpoints and where they came from."""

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
    _progress,
    app,
)


@app.command()
def pretrain(
    config: ConfigPath,
    set_: SetOption = None,
    workers: Annotated[int, typer.Option(help="spawned processes collecting demonstrations")] = 2,
    ship: Annotated[bool, typer.Option(help="also copy it into the repository's checkpoints/ (see README)")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Pretrain the embedded base policy: expert demos -> LeRobot dataset -> lerobot-train (reused if done)."""
    from veritas_core.generators.pretrain import pretrain as run_pretrain
    from veritas_core.shipped import ship as ship_checkpoint

    experiment = _load_or_exit(config, set_)
    with _progress(json_out) as progress:
        result = run_pretrain(experiment, workers=workers, on_progress=progress)
    payload = {"checkpoint": str(result.checkpoint), "dataset": str(result.dataset), "pretrain_id": result.pretrain_id,
               "reused": result.reused, "seconds": result.seconds}  # fmt: skip
    if ship:
        payload["shipped"] = str(ship_checkpoint(result.checkpoint.parent, experiment.data_root))
    if json_out:
        _print_json(payload)
        return
    verb = "reused" if result.reused else f"trained in {result.seconds:.0f} s"
    typer.echo(f"checkpoint {result.checkpoint} ({verb})\ndemonstrations {result.dataset}")
    if ship:
        typer.echo(f"shipped as {payload['shipped']}: commit it (tests/test_shipped.py checks it is current)")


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
    from veritas_core.generators import resolve_checkpoint
    from veritas_core.pipeline.flywheel import finetune as flywheel_finetune
    from veritas_core.training.finetune import FinetuneInputError

    experiment = _load_or_exit(config, set_)
    f = experiment.finetune
    base = Path(checkpoint or resolve_checkpoint(experiment))
    root = experiment.data_root
    if f.mix_pretrain_fraction > 0:
        from veritas_core.data.export import ExportError, mix_with_pretraining
        from veritas_core.training.finetune import pretraining_dataset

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
def blend(
    tuned: Annotated[list[Path], typer.Argument(help="fine-tunes of --parent (pretrained_model folders)")],
    parent: Annotated[Path, typer.Option(help="the checkpoint they were fine-tuned from")],
    weight: Annotated[float, typer.Option(help="the fine-tune's share, (0, 1]; 1: no pull-back")] = 1.0,
    root: Annotated[Path | None, typer.Option(help="data root the checkpoint is published in")] = None,
    json_out: JsonFlag = False,
) -> None:
    """A checkpoint made from fine-tunes in weight space, no training: their mean where several are given (a model
    soup of training seeds), then pulled back toward --parent by --weight (WiSE-FT, what finetune.interpolate does
    after a round's fine-tune). Published under its content id, so `veritas eval --plain --checkpoint` and
    `veritas experiment compare-checkpoints` measure it like any fine-tune."""
    from veritas_core.runtime_env import data_root
    from veritas_core.training.finetune import average, interpolate

    out = Path(root) if root else data_root()
    try:
        soup = average(parent, tuned, out) if len(tuned) > 1 else Path(tuned[0])
        model = interpolate(parent, soup, weight, out)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if json_out:
        _print_json({"checkpoint": str(model), "parent": str(parent), "members": [str(t) for t in tuned],
                     "weight": weight})  # fmt: skip
        return
    typer.echo(f"blended {len(tuned)} fine-tune(s) of {parent} at weight {weight} -> {model}")


@app.command()
def lineage(checkpoint: Annotated[Path, typer.Argument(help="a pretrained_model folder")], json_out: JsonFlag = False):
    """The chain from a checkpoint back to the rollouts and demonstrations that trained it."""
    from veritas_core.training.finetune import lineage_chain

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
