"""`veritas sim ...`: the embedded MuJoCo suite on its own: the scripted expert, the camera, contact sheets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flows.cli.common import (
    JsonFlag,
    _print_json,
    _show,
    console,
    sim_app,
)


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
    from veritas_core.analysis.expert_check import expert_success_report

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
