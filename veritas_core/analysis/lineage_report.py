"""What a lineage shows: success per round, unsteered and steered with 95% intervals, as a plot and a Markdown
report (rows from veritas_core.pipeline.lineage.lineage_rows), so a person who looks after a week of nights sees
whether the policy improved."""

from __future__ import annotations

import json
from pathlib import Path

from veritas_core.analysis.report import save_png
from veritas_core.atomic_io import atomic_write_bytes


def percent(rate: dict | None) -> str:
    if not rate:
        return "-"
    return f"{rate['rate'] * 100:.1f} [{rate['ci95_low'] * 100:.0f}, {rate['ci95_high'] * 100:.0f}]"


def signed(diff: dict | None) -> str:
    if not diff:
        return "-"
    return f"{diff['mean'] * 100:+.1f} [{diff['ci95_low'] * 100:+.1f}, {diff['ci95_high'] * 100:+.1f}]"


def number(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


PHASES = ("collection", "verifier", "finetune", "evaluation")


def phase_seconds(row: dict, separator: str) -> str:
    """A round's wall time per phase, in PHASES order ('-' where a phase did not run)."""
    seconds = row.get("seconds") or {}
    return separator.join(f"{seconds[k]:.0f}" if k in seconds else "-" for k in PHASES)


def plot_lineage(rows: list[dict], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 3.6), dpi=110)
    for key, label, shift in (("unsteered", "unsteered", -0.05), ("steered", "steered", 0.05)):
        points = [(r["round"], r[key]) for r in rows if r.get(key)]
        if not points:
            continue
        x = [k + shift for k, _ in points]
        y = [p["rate"] * 100 for _, p in points]
        err = [[(p["rate"] - p["ci95_low"]) * 100 for _, p in points],
               [(p["ci95_high"] - p["rate"]) * 100 for _, p in points]]  # fmt: skip
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xticks([r["round"] for r in rows])
    ax.set_xlabel("round (0 = base policy)")
    ax.set_ylabel("success % (95% CI)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_png(fig, path)


def lineage_markdown(name: str, rows: list[dict], plot: Path | None, per_task: int | None) -> str:
    lines = [f"# Lineage {name}", "",
             f"Success on the evaluation layouts ({per_task} per task), 95% Clopper-Pearson intervals; round 0 is "
             "the base policy. Gain: the round's fine-tuned policy against its parent, unsteered, paired on "
             "layout and sampling seed (95% bootstrap). Distillation efficiency: (fine-tuned unsteered - parent "
             "unsteered) / (parent steered - parent unsteered). Tau: the collecting verifier's Kendall tau with "
             "the privileged lookahead on the decisions it collected (a collection is audited by replay when "
             "the next round starts, so the last round's is blank until then); verifier "
             "efficiency: the share of the lookahead's headroom over a random pick that its choices took there.",
             ""]  # fmt: skip
    if plot:
        lines += [f"![success per round]({Path(plot).name})", ""]
    lines += ["| round | checkpoint | unsteered % | steered % | gain (pts) | kept / collected | D_auto | "
              "efficiency | tau | verifier efficiency | collect / verifier / fine-tune / eval (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        phases = phase_seconds(r, " / ")
        made = f"{r['kept']} / {r['collected']}" if "kept" in r else "-"
        lines.append(f"| {r['round']} | `{r['checkpoint']}` | {percent(r['unsteered'])} | {percent(r['steered'])} | "
                     f"{signed(r.get('gain'))} | {made} | {r.get('d_auto', '-') if r['round'] else '-'} | "
                     f"{number(r.get('distillation_efficiency'))} | {number(r.get('verifier_tau'))} | "
                     f"{number(r.get('verifier_efficiency'))} | {phases if r['round'] else '-'} |")  # fmt: skip
    notes = validation_notes(rows)
    return "\n".join(lines + (["", *notes] if notes else [])) + "\n"


def validation_notes(rows: list[dict]) -> list[str]:
    """One line per round whose fine-tune was validated (finetune.validation_episodes_per_task): kept or not."""
    out = []
    for r in rows:
        v = r.get("validation")
        if v:
            verdict = "kept" if v["keep"] else "not kept: the parent carries on"
            out.append(f"Round {r['round']}: the fine-tune succeeded {v['fine_tuned']} times on {v['trials']} fresh "
                       f"collection layouts against its parent's {v['parent']}, unsteered; {verdict}.")  # fmt: skip
    return out


def _eval_ids(summary: dict, label: str) -> list[str]:
    return [b["batch_id"] for b in summary.get("eval_batches", []) if b.get("label") == label]


def lineage_comparisons(manifest: dict, store_root: str | Path) -> dict:
    """Whether the wheel compounds, not only each round against its parent: paired on the evaluation layouts and
    sampling seeds (95% bootstrap), every round's policy unsteered against the base's (`vs_base`), and steered
    against round 1's policy steered (`steered_vs_round1`, rounds >= 2). A round whose fine-tune was not kept is
    its parent's policy. Keyed by round (as text: JSON keys)."""
    from veritas_core.analysis.comparison import paired_differences  # lazily: it reads the store

    policies = []  # per round >= 1: (unsteered ids, steered ids) of the policy the round left
    base = None
    for entry in manifest["rounds"]:
        summary = json.loads(Path(entry["summary"]).read_text())
        if base is None:
            base = _eval_ids(summary, "base")
        tuned = summary["checkpoint_out"] != summary["checkpoint_in"]
        policies.append((_eval_ids(summary, "fine-tuned" if tuned else "base"),
                         _eval_ids(summary, "fine-tuned + steered" if tuned else "steered")))  # fmt: skip

    def overall(a: list[str], b: list[str]) -> dict | None:
        return paired_differences(str(store_root), a, b).get("overall") if a and b else None

    round1_steered = policies[0][1] if policies else []
    return {"vs_base": {str(k): overall(base or [], u) for k, (u, _) in enumerate(policies, start=1)},
            "steered_vs_round1": {str(k): overall(round1_steered, s)
                                  for k, (_, s) in enumerate(policies, start=1) if k >= 2}}  # fmt: skip


# what results/ keeps of a lineage row: no machine paths
SUMMARY_ROW_KEYS = ("round", "checkpoint", "unsteered", "steered", "gain", "kept", "collected", "d_auto",
                    "collect_success", "verifier", "verifier_tau", "verifier_efficiency", "distillation_efficiency",
                    "seconds", "finished")  # fmt: skip


def lineage_summary(name: str, manifest: dict, rows: list[dict], comparisons: dict, per_task: int | None) -> dict:
    """The lineage as one small JSON document (`<lineage folder>/summary.json`, copied into results/ by
    `veritas experiment results`): its rounds, their comparisons with the base and with round 1, and how it was
    made (the command, config hash and code version of its last round)."""
    last = manifest["rounds"][-1] if manifest["rounds"] else {}
    split = json.loads(Path(last["summary"]).read_text()).get("split", "dev") if last else "dev"
    return {"experiment": "lineage", "config": name, "config_hash": last.get("config_hash"),
            "code_version": last.get("code_version"), "command": rebuild_command(last),
            "episodes_per_task": per_task, "split": split, "sampling_seed": 0,
            "rounds": [{k: r[k] for k in SUMMARY_ROW_KEYS if k in r} for r in rows], **comparisons}  # fmt: skip


def rebuild_command(last_round: dict) -> str:
    """The command that builds the lineage up to its last round: the round's own command (config and --set
    options, as `veritas flywheel` records them) with `--until K`, since a config's flywheel.rounds need not be K."""
    command = last_round.get("command") or "veritas flywheel"
    if not last_round or not command.startswith("veritas flywheel"):
        return command
    return f"{command} --until {last_round['round']}"


def write_lineage_report(name: str, rows: list[dict], folder: Path, per_task: int | None) -> dict:
    """report.md and lineage.png in `folder` (atomic: a killed run leaves the previous report)."""
    folder = Path(folder)
    plot = plot_lineage(rows, folder / "lineage.png", f"lineage {name}: success per round") if rows else None
    markdown = lineage_markdown(name, rows, plot, per_task)
    report = atomic_write_bytes(folder / "report.md", markdown.encode())
    return {"report": str(report), "plot": str(plot) if plot else None, "markdown": markdown}
