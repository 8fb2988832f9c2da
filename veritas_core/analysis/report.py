"""Per-round reports: success bars with 95% interval error bars (matplotlib PNG), trace overlays of a few
steered episodes, and a Markdown report with the tables and where the round's data, checkpoint and logs are."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from veritas_core.analysis.results import _audit_table, _failure_table, summarise_experiment, validation_line
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.data.store import EpisodeStore, batch_rows
from veritas_core.images import decode_png
from veritas_core.planning.overlay import save_overlay
from veritas_core.planning.trace import Plan


def fmt_rate(r: dict) -> str:
    return f"{r['rate']:.2f} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}] ({r['successes']}/{r['trials']})"


def fmt_diff(d: dict) -> str:
    return f"{d['mean']:+.2f} [{d['ci95_low']:+.2f}, {d['ci95_high']:+.2f}]"


def fmt_auroc(a: dict | None) -> str:
    return f"{a['auroc']:.2f} [{a['ci95_low']:.2f}, {a['ci95_high']:.2f}]" if a else "- (one class only)"


def plot_success(table: dict[str, dict[str, dict]], path: Path, title: str) -> Path:
    """Grouped bars: one group per task (and overall), one bar per condition, Clopper-Pearson error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(table)
    first = next(iter(table.values()))
    tasks = [t for t in first if t != "overall"] + (["overall"] if "overall" in first else [])
    width = 0.8 / max(len(labels), 1)
    fig, ax = plt.subplots(figsize=(1.6 + 1.7 * len(tasks), 3.6), dpi=110)
    for i, label in enumerate(labels):
        rows = [table[label].get(t) for t in tasks]
        x = np.arange(len(tasks)) + (i - (len(labels) - 1) / 2) * width
        rate = np.array([r["rate"] if r else np.nan for r in rows])
        low = np.array([r["rate"] - r["ci95_low"] if r else 0 for r in rows])
        high = np.array([r["ci95_high"] - r["rate"] if r else 0 for r in rows])
        ax.bar(x, rate, width, yerr=[low, high], capsize=3, label=label)
    ax.set_xticks(np.arange(len(tasks)), [t.replace("_", "\n") for t in tasks], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success at the final step")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left", ncols=min(len(labels), 4))
    ax.grid(axis="y", alpha=0.3)
    return save_png(fig, path)


def trace_overlays(store_root: str, batch_ids: list[str], out_dir: Path, count: int) -> list[Path]:
    """The plan and the executed end-effector path on the first frame, for up to `count` steered episodes
    (successes and failures alternately, so both are seen)."""
    store = EpisodeStore(store_root)
    rows = [r for r in batch_rows(store, batch_ids) if r["plan_json"]]
    wins, losses = [r for r in rows if r["success"]], [r for r in rows if not r["success"]]
    picked = [r for pair in zip(wins, losses, strict=False) for r in pair][:count]
    picked += [r for r in wins + losses if r not in picked][: count - len(picked)]
    if not picked:
        return []
    steps = store.steps([r["episode_id"] for r in picked]).to_pylist()
    paths = []
    for r in picked:
        mine = [s for s in steps if s["episode_id"] == r["episode_id"]]
        first = decode_png(mine[0]["frame_png"])
        path = Path(out_dir) / f"{r['task']}-{r['episode_id']}-{'success' if r['success'] else 'failure'}.png"
        save_overlay(path, first, Plan.from_dict(json.loads(r["plan_json"])),
                     ee_path=np.array([s["ee_px"] for s in mine]))  # fmt: skip
        paths.append(path)
    return paths


def round_markdown(summary: dict, plot: Path | None, overlays: list[Path], out_dir: Path) -> str:
    """The round report. `summary` is what `flows.flywheel.flywheel_round` gathers (ids, paths, tables)."""
    k = summary["round"]
    lines = [f"# Flywheel round {k}: {summary['config_name']}", "",
             f"Config hash `{summary['config_hash']}`, code `{summary['code_version']}`. Planner: "
             f"{summary['planner']}; verifier `{summary['verifier']}`, N = {summary['n']}, "
             f"H_exec = {summary['exec_horizon']}. Success is the simulator's, at the final step; intervals are 95% "
             "Clopper-Pearson; differences are paired by layout and sampling seed with 95% bootstrap intervals.", "",
             "## Collection (steered, Algorithm 1 phase 1)", "",
             "| task | episodes | successes |", "|---|---|---|"]  # fmt: skip
    for b in summary["collect"]:
        lines.append(f"| {b['task']} | {b['trials']} | {fmt_rate(b)} |")
    unplanned = [(b["purpose"], b["task"], b.get("plan_errors", 0)) for b in
                 summary["collect"] + summary.get("eval_batches", []) if b.get("plan_errors")]  # fmt: skip
    if unplanned:
        lines += ["", "Episodes without a plan (the planner's reply was rejected or its endpoint failed; they ran "
                  "unsteered and are marked `plan_error` in the store): "
                  + ", ".join(f"{n} in {purpose} {task}" for purpose, task, n in unplanned) + "."]  # fmt: skip
    sel = summary["selection"]
    lines += ["", f"Selection `{sel['selection_id']}` ({sel['rule']}, store version {sel['store_version']}): "
              f"{sel['episodes']} episodes -> D_auto.", ""]  # fmt: skip
    if summary.get("validation"):
        lines += [validation_line(summary["validation"]), ""]
    lines += ["## Evaluation", "", f"{summary['eval_episodes_per_task']} evaluation layouts per task "
              f"({layouts_of(summary)}), sampling seed 0.", ""]  # fmt: skip
    if summary["eval"]:
        lines += table_markdown(summary["eval"], summary.get("differences"))
    if plot is not None:
        lines += ["", f"![success per task and condition]({plot.relative_to(out_dir)})"]
    if overlays:
        lines += ["", "## Trace overlays", "", "Plan (waypoints with tolerance circles, object boxes) and the executed "
                  "end-effector path (magenta) on the first frame. Offline planner = VLM stand-in.", ""]  # fmt: skip
        lines += [f"![{p.stem}]({p.relative_to(out_dir)})" for p in overlays]
    lines += [
        "",
        "## Where things are",
        "",
        f"- base checkpoint: `{summary['checkpoint_in']}`",
        f"- fine-tuned checkpoint: `{summary.get('fine_tuned') or summary['checkpoint_out']}` (`veritas lineage` "
        "prints its chain)",
    ]
    if summary.get("finetuned_from"):  # flywheel.finetune_from base: fine-tuned from the lineage's base
        lines += [
            f"- fine-tuned from the lineage's base `{summary['finetuned_from']}`, not from the checkpoint "
            "that collected (above)"
        ]
    lines += [f"- the round's checkpoint: `{summary['checkpoint_out']}`",
              f"- D_auto: `{summary['dataset']['auto']}`", f"- trained on: `{summary['dataset']['dataset']}`",
              f"- episode store: `{summary['store']}` (version {summary['store_version']})",
              f"- MCAP logs: `{summary['mcap_dir']}` (one file per episode, named by episode id)"]  # fmt: skip
    return "\n".join(lines) + "\n"


def write_round_report(summary: dict, out_dir: Path, overlays: int = 4) -> dict:
    """report.md, success.png and overlays/ under `out_dir`; returns their paths and the Markdown."""
    out_dir = Path(out_dir)
    title = f"round {summary['round']}: success per task (95% CI)"
    plot = plot_success(summary["eval"], out_dir / "success.png", title) if summary["eval"] else None
    steered = [b["batch_id"] for b in summary["collect"]]
    images = trace_overlays(summary["store"], steered, out_dir / "overlays", overlays) if overlays else []
    markdown = round_markdown(summary, plot, images, out_dir)
    report = atomic_write_bytes(out_dir / "report.md", markdown.encode())
    atomic_write_bytes(out_dir / "summary.json", json.dumps(summary, indent=2).encode())
    return {"report": str(report), "plot": str(plot) if plot else None, "overlays": [str(p) for p in images],
            "markdown": markdown}  # fmt: skip


def plot_reliability(calibrations: dict[str, dict], path: Path, title: str) -> Path:
    """Success rate per score bin (score rescaled to [0, 1] per verifier), with 95% intervals, one line each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.6, 3.6), dpi=110)
    for label, c in calibrations.items():
        bins = [b for b in c["bins"] if b["episodes"]]
        if not bins:
            continue
        x = np.array([(b["score_low"] + b["score_high"]) / 2 for b in bins])
        rate = np.array([b["rate"] for b in bins])
        err = [rate - np.array([b["ci95_low"] for b in bins]), np.array([b["ci95_high"] for b in bins]) - rate]
        matched = (c.get("matched") or {}).get("auroc")
        auc = matched["auroc"] if matched else float("nan")
        ax.errorbar(x, rate, yerr=err, marker="o", capsize=3, label=f"{label} (AUROC {auc:.2f})")
    ax.plot([0, 1], [0, 1], color="grey", linestyle=":", linewidth=1)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("length-matched episode score (rescaled to its range)")
    ax.set_ylabel("success rate")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_png(fig, path)


def save_png(fig, path: Path) -> Path:
    """A matplotlib figure as a PNG, written atomically (a killed run leaves the previous picture), then closed."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def table_markdown(table: dict[str, dict[str, dict]], differences: dict[str, dict] | None = None) -> list[str]:
    labels = list(table)
    tasks = list(next(iter(table.values())))
    lines = ["| task | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for t in tasks:
        lines.append(f"| {t} | " + " | ".join(fmt_rate(table[label][t]) if t in table[label] else "-"
                                                for label in labels) + " |")  # fmt: skip
    if differences:
        lines += ["", "Paired differences (same layouts and sampling seeds), 95% bootstrap intervals:", "",
                  "| task | " + " | ".join(differences) + " |", "|---" * (len(differences) + 1) + "|"]  # fmt: skip
        for t in tasks:
            cells = [fmt_diff(d[t]) if t in d else "-" for d in differences.values()]
            lines.append(f"| {t} | " + " | ".join(cells) + " |")
    return lines


def layouts_of(summary: dict) -> str:
    """Which evaluation layouts a summary's figures come from, in words."""
    if summary.get("split") == "test":
        return "test split: random layouts from seed 9,000,000, none shared with the development split"
    return f"development split: the fixed layouts first, then random from seed {summary['eval_seed']}"


def write_experiment_report(summary: dict, out_dir: Path) -> dict:
    """An experiment's report.md, success.png (and reliability.png with calibration), results.json."""
    out_dir = Path(out_dir)
    lines = [f"# Experiment `{summary['experiment']}`: {summary['config_name']}", "", summary["description"], "",
             f"Checkpoint `{summary['checkpoint']}`; config hash `{summary['config_hash']}`, code "
             f"`{summary['code_version']}`; {summary['episodes_per_task']} evaluation layouts per task "
             f"({layouts_of(summary)}), sampling seed 0; success is the "
             "simulator's at the final step; 95% Clopper-Pearson intervals. Planner: "
             f"{summary['planner']}.", ""]  # fmt: skip
    lines += table_markdown(summary["table"], summary.get("differences"))
    plot = plot_success(summary["table"], out_dir / "success.png", f"{summary['experiment']}: success (95% CI)")
    lines += ["", f"![success]({plot.name})"]
    reliability = None
    if summary.get("calibration"):
        lines += ["", "## Calibration: does the verifier's score predict success?", "",
                  "Per episode, the executed candidate's score at each decision, averaged over the first k decisions "
                  "(k = the shortest episode's count: length-matched) and over all of them (confounded by episode "
                  "length: a random verifier's all-decision AUROC is not 0.5). AUROC for success with a 95% "
                  "bootstrap interval; reliability = success rate per bin of the length-matched score (rescaled to "
                  "its range).", "",
                  "| verifier | AUROC, first k decisions [95% CI] | k | AUROC, all decisions [95% CI] | episodes | "
                  "successes |", "|---|---|---|---|---|---|"]  # fmt: skip
        for label, c in summary["calibration"].items():
            matched = c.get("matched") or {}
            a = c["auroc"]
            lines.append(f"| {label} | {fmt_auroc(matched.get('auroc'))} | {matched.get('decisions', '-')} | "
                         f"{fmt_auroc(a)} | {c['episodes']} | {a['successes'] if a else '-'} |")  # fmt: skip
        reliability = plot_reliability(summary["calibration"], out_dir / "reliability.png", "verifier calibration")
        lines += ["", f"![reliability]({reliability.name})"]
    if summary.get("recipes"):
        lines += ["", "## Fine-tuning recipes", "", "| recipe | what it is | steps | lr | replay | rule | labels | "
                  "kept | distillation efficiency |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for name, r in summary["recipes"].items():
            f, eff = r["finetune"], r.get("distillation_efficiency")
            shown, labels = "-" if eff is None else f"{eff:+.2f}", r.get("action_labels", "-")
            lines.append(f"| {name} | {r['description']} | {f['steps']} | {f['lr']:g} | {f['mix_pretrain_fraction']} "
                         f"| {r['selection_rule']} | {labels} | {r['kept']} | {shown} |")  # fmt: skip
    if summary.get("audit") or summary.get("failures"):
        small = summarise_experiment(summary)
        lines += _audit_table(small) + _failure_table(small)
    lines += ["", f"Command: `{summary['command']}`. Episode store: `{summary['store']}`."]
    markdown = "\n".join(lines) + "\n"
    report = atomic_write_bytes(out_dir / "report.md", markdown.encode())
    atomic_write_bytes(out_dir / "results.json", json.dumps(summary, indent=2).encode())
    return {"report": str(report), "plot": str(plot), "reliability": str(reliability) if reliability else None,
            "markdown": markdown, "results": str(out_dir / "results.json")}  # fmt: skip


RESULTS_BEGIN, RESULTS_END = "<!-- results:begin (veritas experiment results) -->", "<!-- results:end -->"


def replace_results_section(readme: Path, section: str) -> Path:
    """Swap the text between the results markers of `readme` for `section` (atomically)."""
    text = Path(readme).read_text()
    if RESULTS_BEGIN not in text or RESULTS_END not in text:
        raise ValueError(f"{readme} has no results markers ({RESULTS_BEGIN} ... {RESULTS_END})")
    head, rest = text.split(RESULTS_BEGIN, 1)
    _, tail = rest.split(RESULTS_END, 1)
    return atomic_write_bytes(readme, f"{head}{RESULTS_BEGIN}\n{section}{RESULTS_END}{tail}".encode())
