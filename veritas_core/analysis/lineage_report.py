"""What a lineage shows: success per round, unsteered and steered with 95% intervals, as a plot and a Markdown
report (rows from veritas_core.pipeline.lineage.lineage_rows), so a person who looks after a week of nights sees
whether the policy improved."""

from __future__ import annotations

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
             "the privileged lookahead on the decisions it collected (audited collections only); verifier "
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


def write_lineage_report(name: str, rows: list[dict], folder: Path, per_task: int | None) -> dict:
    """report.md and lineage.png in `folder` (atomic: a killed run leaves the previous report)."""
    folder = Path(folder)
    plot = plot_lineage(rows, folder / "lineage.png", f"lineage {name}: success per round") if rows else None
    markdown = lineage_markdown(name, rows, plot, per_task)
    report = atomic_write_bytes(folder / "report.md", markdown.encode())
    return {"report": str(report), "plot": str(plot) if plot else None, "markdown": markdown}
