"""The registered analyses (veritas_core/analysis/registry.py): what each reads from the store, its inputs, and
the tables of its summary. The computations live in their modules (selection_replay, input_ceiling,
grounding_check, comparison); this file says which episodes each one is given and how its summary is shown.
Those modules load MuJoCo, torch and pyarrow, and the CLI reads the inputs here when it starts (to build its
commands), so each analysis imports its computation when it runs.

- `replay-selection`: selection rules replayed on the audited decisions a counterfactual model steered;
- `input-ceiling`: PRIVILEGED reference, the student given the re-simulated scene state;
- `label-scaling`: the student trained on growing sets of simulator labels;
- `reach-check`: where a policy's arm went in its unsteered episodes;
- `compare-checkpoints`: two policies' unsteered success, paired on layouts and sampling seeds;
- `grounding-check`: which objects a round's scene policies attend to, and where their arms went.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from veritas_core.analysis.registry import AnalysisError, AnalysisInputs, SummaryTable, cell, given, register_analysis
from veritas_core.steering.condition import Condition


def audited_collection(rows: list[dict], checkpoint: str, spec: str) -> list[str]:
    """Episode ids of `ROUND:VERIFIER[+ROUND:VERIFIER...]`, audited collection episodes of `checkpoint`; a trailing
    `/2` keeps every other episode (half the labels)."""
    spec, half = (spec[:-2], True) if spec.endswith("/2") else (spec, False)
    ids = []
    for part in spec.split("+"):
        round_k, _, verifier = part.partition(":")
        mine = [r for r in rows if r["checkpoint_id"] == checkpoint and r["split"] == "train"
                and r["round"] == int(round_k) and r["verifier"] == verifier]  # fmt: skip
        if mine and not any(r["audited"] for r in mine):
            raise AnalysisError(
                f"{part}: {len(mine)} collection episodes of {checkpoint}, none audited yet "
                "(a round's collection is audited by replay when the next round starts)"
            )
        ids += sorted(r["episode_id"] for r in mine if r["audited"])
    return ids[::2] if half else ids


def _collection_rows(context) -> list[dict]:
    from veritas_core.data.store import labelled_ids

    columns = ["episode_id", "checkpoint_id", "verifier", "split", "audit_s", "round"]
    rows = context.store.episodes(context.version, frames=False).select(columns).to_pylist()
    audited = labelled_ids(context.store, rows)  # at collection or by replay since
    return [r | {"audited": r["episode_id"] in audited} for r in rows]


def _check_collection_spec(name: str, spec: str) -> None:
    body = spec[:-2] if spec.endswith("/2") else spec
    for part in body.split("+"):
        round_k, colon, verifier = part.partition(":")
        if not (round_k.isdigit() and colon and verifier):
            raise ValueError(f"{name}: {spec!r}: expected ROUND:VERIFIER (several joined by +, a trailing /2 for half)")


# --- replay-selection ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplaySelectionInputs(AnalysisInputs):
    model: str = given("the counterfactual model as conditions name it (learned/...pt)")
    checkpoint: str | None = given("only episodes of this checkpoint id", None)
    split: str | None = given("only this split: test, or eval (the development layouts)", None)
    batch: list[str] = given("only these batch ids (repeatable)", [])
    n: list[int] = given("candidate counts to replay (repeatable; default 2 4 8)", [2, 4, 8])
    trace: bool = given("also the paper's trace score combined with the student's", False)
    trace_preset: str | None = given("the trace's VERITAS preset (e.g. informative)", None)


def _replay_tables(summary: dict) -> list[SummaryTable]:
    tables = []
    for count, entry in summary["by_n"].items():
        rows = [
            (
                rule,
                cell(m["gain"], m["gain_ci95"], 3),
                cell(m["efficiency"], m["efficiency_ci95"], 2),
                f"{m['harm']:.3f}",
                f"{m['stage_up']:.3f}",
                f"{m['stage_down']:.3f}",
                f"{m['drawn']:.1f}",
            )
            for rule, m in entry["rules"].items()
        ]
        tables.append(
            SummaryTable(
                f"n = {count}: {entry['decisions']} decisions of {entry['episodes']} episodes, "
                f"oracle gain {entry['oracle_gain']:.3f}",
                ("rule", "gain [95% CI]", "efficiency [95% CI]", "harm", "stage up", "stage down", "drawn"),
                rows,
            )
        )
    if summary["trace"]:
        rows = [
            (
                label,
                cell(m["gain"], m["gain_ci95"], 3),
                cell(m["efficiency"], m["efficiency_ci95"], 2),
                f"{m['harm']:.3f}",
                f"{m['kendall_tau']:.3f}",
            )
            for label, m in summary["trace"].items()
            if label != "decisions"
        ]
        tables.append(
            SummaryTable(
                f"student + w x trace (argmax), {summary['trace']['decisions']} decisions at n = N",
                ("combination", "gain [95% CI]", "efficiency [95% CI]", "harm", "kendall tau"),
                rows,
            )
        )
    return tables


@register_analysis("replay-selection", ReplaySelectionInputs, _replay_tables, summary_name="selection-replay")
def replay_selection(context, inputs: ReplaySelectionInputs) -> dict:
    """Selection rules (argmax, lcb, worst, conservative, soft best-of-N, adaptive N) replayed offline on the
    audited decisions a counterfactual model steered: each rule's potential gain over the policy's own sample,
    harm, and candidates drawn (veritas_core/analysis/selection_replay.py). Decision-level, not success."""
    from veritas_core.analysis.selection_replay import replay_store, steered_episodes, trace_scores

    store, version = context.store, context.version
    episodes = steered_episodes(store, inputs.model, inputs.checkpoint, inputs.split, inputs.batch, version)
    try:
        traced = None
        if inputs.trace:  # the paper form, planned by the config's planner (the offline stand-in by default)
            traced = trace_scores(store, episodes, version, context.camera, context.planner(), inputs.trace_preset)
        summary = replay_store(
            store, episodes, str(context.data_root / inputs.model), version, n_values=tuple(inputs.n), trace=traced
        )
    except (ValueError, FileNotFoundError) as exc:
        raise AnalysisError(str(exc)) from None
    trace = Condition.of("veritas", **({"preset": inputs.trace_preset} if inputs.trace_preset else {}))
    return {"trace_verifier": str(trace) if inputs.trace else None, **summary}


# --- input-ceiling ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InputCeilingInputs(AnalysisInputs):
    checkpoint: str = given("checkpoint id whose audited episodes are used")
    model: str = given("held-out decisions: the audited episodes this model steered")
    test_split: str = given("split of the held-out episodes", "test")
    batch: list[str] = given("only these held-out batch ids (repeatable)", [])
    steps: int = given("gradient steps per ensemble member", 2000)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"steps: {self.steps} is not a positive number of gradient steps")


def _ceiling_tables(summary: dict) -> list[SummaryTable]:
    rows = []
    for name, m in summary["students"].items():
        a, c = m["argmax"], m["conservative"]
        rows.append(
            (
                name,
                f"{m['kendall_tau']:.3f}",
                cell(a["efficiency"], a["efficiency_ci95"], 2),
                f"{a['harm']:.3f}",
                cell(c["efficiency"], c["efficiency_ci95"], 2),
            )
        )
    return [
        SummaryTable(
            f"PRIVILEGED reference: {summary['test_decisions']} held-out decisions, argmax at N",
            ("student", "kendall tau", "efficiency [95% CI]", "harm", "conservative: efficiency"),
            rows,
        )
    ]


@register_analysis("input-ceiling", InputCeilingInputs, _ceiling_tables)
def ceiling_of_inputs(context, inputs: InputCeilingInputs) -> dict:
    """PRIVILEGED reference: the counterfactual student retrained with the simulator's scene state appended to
    its inputs (re-simulated from the logged actions), against the student, on the same held-out decisions: which
    link holds its ranking (veritas_core/analysis/input_ceiling.py). Trained on the checkpoint's audited plain
    collection episodes (round 0), as the verifier comparison trains the student."""
    from veritas_core.analysis.input_ceiling import input_ceiling
    from veritas_core.analysis.selection_replay import steered_episodes

    train = audited_collection(_collection_rows(context), inputs.checkpoint, "0:first_sample")
    test = steered_episodes(
        context.store, inputs.model, inputs.checkpoint, inputs.test_split, inputs.batch, context.version
    )
    if not train or not test:
        raise AnalysisError(f"{len(train)} audited collection and {len(test)} held-out episodes found")
    summary = input_ceiling(context.store, train, test, context.camera, context.version, steps=inputs.steps)
    return {"held_out": {"model": inputs.model, "split": inputs.test_split, "batches": sorted(inputs.batch)}, **summary}


# --- label-scaling ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelScalingInputs(AnalysisInputs):
    checkpoint: str = given("checkpoint id whose audited collection episodes are used")
    train: list[str] = given("NAME=ROUND:VERIFIER, several joined by +, a trailing /2 for half (repeatable)")
    test: str = given("held-out ROUND:VERIFIER (other collection layouts)", "0:first_sample")

    def __post_init__(self) -> None:
        if not self.train:
            raise ValueError("train: name at least one set of labelled episodes")
        for item in self.train:
            name, equals, spec = item.partition("=")
            if not (name and equals):
                raise ValueError(f"train: {item!r}: expected NAME=ROUND:VERIFIER")
            _check_collection_spec("train", spec)
        _check_collection_spec("test", self.test)


def _scaling_tables(summary: dict) -> list[SummaryTable]:
    rows = [
        (
            name,
            str(m["train_episodes"]),
            f"{m['kendall_tau']:.3f}",
            cell(m["argmax"]["efficiency"], m["argmax"]["efficiency_ci95"], 2),
            f"{m['argmax']['harm']:.3f}",
        )
        for name, m in summary["students"].items()
    ]
    held_out = summary.get("inputs", {}).get("test", "")
    return [
        SummaryTable(
            f"student by labels: {summary['test_decisions']} held-out decisions ({held_out}), argmax at N",
            ("trained on", "episodes", "kendall tau", "efficiency [95% CI]", "harm"),
            rows,
        )
    ]


@register_analysis("label-scaling", LabelScalingInputs, _scaling_tables)
def labels_and_ranking(context, inputs: LabelScalingInputs) -> dict:
    """The counterfactual student trained on growing sets of simulator labels (audited collection episodes of the
    flywheel's rounds), all scored on the same held-out collection decisions of another round's layouts: does more
    labelled data lift its ranking? Collection layouts only (veritas_core/analysis/selection_replay.py)."""
    from veritas_core.analysis.selection_replay import label_scaling

    rows = _collection_rows(context)
    sets = {
        name: audited_collection(rows, inputs.checkpoint, spec)
        for name, _, spec in (item.partition("=") for item in inputs.train)
    }
    held_out = audited_collection(rows, inputs.checkpoint, inputs.test)
    empty = [name for name, ids in sets.items() if not ids] + ([] if held_out else ["test"])
    if empty:
        raise AnalysisError(f"no audited collection episodes for {', '.join(empty)}")
    return label_scaling(context.store, sets, held_out, context.camera, context.version)


# --- reach-check --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReachCheckInputs(AnalysisInputs):
    checkpoint: str = given("a checkpoint id (pretrain-... or ft-...) evaluated in the store")


def _reach_rows(name: str | None, groups: dict) -> list[tuple[str, ...]]:
    rows = []
    for group, m in groups.items():
        distractor = m["median_closest_to_distractor_px"]
        rows.append(
            (
                *([name] if name else []),
                group.replace("_", " "),
                str(m["episodes"]),
                f"{m['median_closest_to_source_px']:.1f}",
                "-" if distractor is None else f"{distractor:.1f}",
                f"{m['reached_source']:.2f}",
            )
        )
    return rows


REACH_COLUMNS = (
    "episodes ended",
    "episodes",
    "closest to the source (px, median)",
    "closest to a distractor (px, median)",
    "reached the source",
)


def _reach_tables(summary: dict) -> list[SummaryTable]:
    title = f"{summary['checkpoint']}: {summary['successes']} of {summary['episodes']} unsteered episodes succeeded"
    return [SummaryTable(title, REACH_COLUMNS, _reach_rows(None, summary["reach"]))]


def _reach_notes(summary: dict) -> list[str]:
    return ["endings: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["endings"].items()))]


@register_analysis("reach-check", ReachCheckInputs, _reach_tables, notes=_reach_notes)
def reach_of_policy(context, inputs: ReachCheckInputs) -> dict:
    """Where a policy's arm went in its unsteered (N = 1) episodes in the store: how they ended (taxonomy), how
    close the end effector's logged pixel path came to the named source and to a distractor, and what a
    wrong-object ending moved, all from the logged frames and proprioception (no simulator state). For any policy,
    scene or not: a base rate near zero reads here as not reaching, or reaching and not grasping."""
    from veritas_core.analysis.grounding_check import moved_check, reach_check
    from veritas_core.analysis.taxonomy import failure_kind

    rows = [
        e
        for e in context.store.episodes(context.version, frames=True).to_pylist()
        if e["checkpoint_id"] == inputs.checkpoint and e["n"] == 1
    ]
    if not rows:
        raise AnalysisError(f"no unsteered episodes of {inputs.checkpoint} in {context.store.root}")
    return {
        "checkpoint": inputs.checkpoint,
        "episodes": len(rows),
        "successes": sum(bool(e["success"]) for e in rows),
        "tasks": dict(Counter(e["task"] for e in rows)),
        "endings": dict(Counter(failure_kind(e) for e in rows)),
        "reach": reach_check(context.store, rows),
        "moved": moved_check(context.store, rows),
    }


# --- compare-checkpoints ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CompareCheckpointsInputs(AnalysisInputs):
    a: str = given("the reference checkpoint id (pretrain-... or ft-...)")
    b: str = given("the checkpoint compared with it")
    split: str = given("the store's split: eval (development layouts) or test", "eval")
    layouts: Literal["all", "fixed", "random"] = given(
        "only the 24 fixed SimplerEnv layouts per task, only the random ones, or all", "all"
    )


def _compare_tables(summary: dict) -> list[SummaryTable]:
    a, b = summary["a"], summary["b"]

    def rate(r: dict) -> str:
        return f"{r['rate']:.3f} ({r['successes']}/{r['trials']})"

    rows = [
        (
            task,
            rate(summary["success"][a][task]),
            rate(summary["success"][b][task]),
            f"{d['mean']:+.3f} [{d['ci95_low']:+.3f}, {d['ci95_high']:+.3f}]",
        )
        for task, d in summary["difference"].items()
    ]
    return [
        SummaryTable(
            f"unsteered success, {b} - {a}, paired on {summary['split']} layouts "
            f"({summary.get('layouts', 'all')}) and sampling seeds",
            ("task", a, b, "difference [95%]"),
            rows,
        )
    ]


@register_analysis("compare-checkpoints", CompareCheckpointsInputs, _compare_tables)
def compare_checkpoints(context, inputs: CompareCheckpointsInputs) -> dict:
    """Two policies' unsteered (N = 1) evaluation episodes in the store, paired by task, layout and sampling seed:
    success(b) - success(a) per task with paired 95% bootstrap intervals. For a knob of the base policy (data,
    augmentation, steps) measured on the same layouts, where two separate tables' intervals overlap and say less."""
    from veritas_core.analysis.comparison import differences_of_rows
    from veritas_core.analysis.stats import rate_with_interval

    a, b, split = inputs.a, inputs.b, inputs.split
    rows = context.store.episodes(context.version, frames=False).to_pylist()

    def of_layouts(label: str) -> bool:  # labels read TASK/fixed/INDEX or TASK/random/SEED
        return inputs.layouts == "all" or f"/{inputs.layouts}/" in label

    chosen = {
        name: [
            e
            for e in rows
            if e["checkpoint_id"] == name and e["n"] == 1 and e["split"] == split and of_layouts(e["label"])
        ]
        for name in (a, b)
    }
    where = split if inputs.layouts == "all" else f"{split} ({inputs.layouts} layouts)"
    for name, episodes in chosen.items():
        if not episodes:
            raise AnalysisError(f"no unsteered {where} episodes of {name} in {context.store.root}")
    differences = differences_of_rows(chosen[a], chosen[b])
    if not differences:
        raise AnalysisError(f"{a} and {b} share no (task, layout, sampling seed) in {context.store.root}")
    # each rate over the paired layouts only: the episodes its difference counts
    keyed = {
        name: {(e["task"], e["label"], e["sample_seed"]): bool(e["success"]) for e in episodes}
        for name, episodes in chosen.items()
    }
    shared = keyed[a].keys() & keyed[b].keys()
    tasks = sorted({key[0] for key in shared})

    def rates(outcomes: dict[tuple, bool]) -> dict:
        table = {
            t: rate_with_interval(sum(outcomes[k] for k in shared if k[0] == t), sum(1 for k in shared if k[0] == t))
            for t in tasks
        }
        table["overall"] = rate_with_interval(sum(outcomes[k] for k in shared), len(shared))
        return table

    return {
        "a": a,
        "b": b,
        "split": split,
        "layouts": inputs.layouts,
        "success": {a: rates(keyed[a]), b: rates(keyed[b])},
        "difference": differences,
    }


# --- grounding-check ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundingCheckInputs(AnalysisInputs):
    summary: Path = given("a flywheel round's summary.json (in its report folder)")
    label: str = given("whose evaluation episodes: a condition label of that round", "fine-tuned")
    decisions: int = given("decisions read per episode, from its start", 6)

    def __post_init__(self) -> None:
        if self.decisions < 1:
            raise ValueError(f"decisions: {self.decisions} is fewer than one decision")


def _grounding_tables(summary: dict) -> list[SummaryTable]:
    attention = []
    for name, groups in summary["attention"].items():
        for group, m in groups.items():
            cells = [m[k] for k in ("source_right", "target_right", "mean_source_weight")]
            attention.append(
                (
                    name,
                    group.replace("_", " "),
                    str(m["episodes"]),
                    str(m["decisions"]),
                    *("-" if v is None else f"{v:.3f}" for v in cells),
                )
            )
    clutter = []
    for name, split in summary["clutter"].items():
        for where in ("near", "far"):
            m = split[where]
            clutter.append(
                (
                    name,
                    f"{where} (<= {split['threshold_px']:.0f} px)" if where == "near" else where,
                    str(m["episodes"]),
                    cell(m["grasped"], m["grasped_ci95"], 2),
                    "-" if m["success"] is None else f"{m['success']:.2f}",
                    str(m["wrong_object"]),
                )
            )
    sweep = []
    for name, groups in summary["sweep"].items():
        for group, m in groups.items():
            share, clearance = m["swept_share_of_passes"], m["median_clearance_cm"]
            sweep.append(
                (
                    name,
                    group.replace("_", " "),
                    str(m["episodes"]),
                    str(m["passed_over_a_distractor"]),
                    f"{m['swept_a_distractor']}" + ("" if share is None else f" ({share:.2f})"),
                    "-" if clearance is None else f"{clearance:.1f}",
                )
            )
    moved = [
        (
            name,
            str(sum(m["wrong_object_moved_most"].values())),
            str(m["wrong_object_moved_most"]["target"]),
            str(m["wrong_object_moved_most"]["distractor"]),
            f"{m['moved_a_distractor']} of {m['episodes']}",
        )
        for name, m in summary["moved"].items()
    ]
    threshold = next(iter(summary["moved"].values()), {}).get("threshold_px", 0.0)
    reach = [row for name, groups in summary["reach"].items() for row in _reach_rows(name, groups)]
    return [
        SummaryTable(
            f"slot attention on {summary['episodes']} logged episodes ({summary['label']}), first "
            f"{summary['decisions']} decisions each",
            (
                "checkpoint",
                "episodes ended",
                "episodes",
                "decisions",
                "source right",
                "target right",
                "mean weight on the source",
            ),
            attention,
        ),
        SummaryTable(
            "where the arm went: the end effector's pixel path against the first frame's detections",
            ("episodes of", *REACH_COLUMNS),
            reach,
        ),
        SummaryTable(
            "the source beside a distractor at the start (detector, first frame) or not",
            ("episodes of", "source", "episodes", "grasped [95% CI]", "success", "wrong object"),
            clutter,
        ),
        SummaryTable(
            "low over a distractor: the finger tips' lowest height where the path crosses its box",
            ("episodes of", "episodes ended", "episodes", "passed over one", "below its top", "clearance (cm, median)"),
            sweep,
        ),
        SummaryTable(
            "what a wrong-object ending moved (detector, first against final frame)",
            (
                "episodes of",
                "wrong-object endings",
                "target moved most",
                "a distractor moved most",
                f"episodes that moved a distractor (> {threshold:.0f} px)",
            ),
            moved,
        ),
    ]


def _grounding_notes(summary: dict) -> list[str]:
    return [f"wrong-object endings that never grasped the source: {summary['wrong_object_never_grasped']}"]


@register_analysis("grounding-check", GroundingCheckInputs, _grounding_tables, notes=_grounding_notes)
def grounding_of_round(context, inputs: GroundingCheckInputs) -> dict:
    """Which objects a round's base and fine-tuned scene policies attend to on the logged frames of its evaluation
    episodes, and how close each condition's arm came to the source and to a distractor, by how the episodes
    ended, and whether a distractor started beside the source: a wrong-object ending with the named object attended
    and reached is not a grounding failure (veritas_core/analysis/grounding_check.py). Reads no simulator state."""
    from veritas_core.analysis.grounding_check import (
        attention_check,
        clutter_check,
        moved_check,
        reach_check,
        sweep_check,
    )
    from veritas_core.hashing import checkpoint_id

    try:
        round_summary = json.loads(Path(inputs.summary).read_text())
        batches = round_summary["eval_batches"]
        checkpoints = {
            "base": Path(round_summary["checkpoint_in"]),
            "fine-tuned": Path(round_summary["checkpoint_out"]),
        }
        by_label: dict[str, set[str]] = {}
        for b in batches:
            by_label.setdefault(b.get("label"), set()).add(b["batch_id"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise AnalysisError(f"{inputs.summary} is not a flywheel round's summary.json ({exc!r})") from None
    if inputs.label not in by_label:
        labels = ", ".join(sorted(str(label) for label in by_label))
        raise AnalysisError(f"no evaluation batches labelled {inputs.label!r} in {inputs.summary}; labels: {labels}")
    store = context.store
    rows = store.episodes(context.version, frames=True).to_pylist()  # with the final frames, for what moved
    of_label = {label: [e for e in rows if e["batch_id"] in ids] for label, ids in by_label.items()}
    try:
        summary = attention_check(store, of_label[inputs.label], checkpoints, decisions=inputs.decisions)
    except ValueError as exc:
        raise AnalysisError(str(exc)) from None
    for name, check in (
        ("reach", reach_check),
        ("clutter", clutter_check),
        ("moved", moved_check),
        ("sweep", sweep_check),
    ):
        summary[name] = {label: check(store, episodes) for label, episodes in of_label.items()}
    return {
        "label": inputs.label,
        "decisions": inputs.decisions,
        "checkpoints": {k: checkpoint_id(v) for k, v in checkpoints.items()},
        **summary,
    }
