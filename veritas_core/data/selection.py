"""Success filtering: which episodes become training data, as a selection named by a content hash.

A selection is (store version, filters: rounds / tasks / split, rule) -> episode ids; its id hashes the rule,
the filters and the ids (not the version: the same episodes read at a later version are the same selection), so a
dataset built from it can be cached on the id. Rules:
- `sim_success`: the simulator's ground truth at the final step (the embedded suite's default);
- `verifier_complete`: the verifier's trace was finished (no ground truth needed);
- `all`: no filtering, every episode (the unverified baseline: what fine-tuning on unfiltered data does);
- `vlm_judge`: a yes/no question about the final frame, as SOAR asks it, for real robots. `OfflineJudge` is the
  embedded stand-in for that VLM (colour detection: is the source on the target in the final frame?), named so
  everywhere; `VLMJudge` asks an OpenAI-compatible endpoint.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from veritas_core.hashing import content_hash
from veritas_core.images import decode_png
from veritas_core.perception.detector import ColorDetector
from veritas_core.perception.grounding import ground_instruction

RULES = ("sim_success", "verifier_complete", "vlm_judge", "all")
JUDGE_PROMPT = ("The image shows a robot workspace after an attempt at: {instruction}. Was the task completed? "
                "Answer with one word: yes or no.")  # fmt: skip
JUDGE_PROMPT_VERSION = "veritas-judge-v1"


@dataclass(frozen=True)
class Selection:
    selection_id: str
    store_version: int
    rule: str
    filters: dict
    episode_ids: tuple[str, ...]
    judged: dict | None = None  # vlm_judge: episode id -> answer

    def to_dict(self) -> dict:
        return {"selection_id": self.selection_id, "store_version": self.store_version, "rule": self.rule,
                "filters": self.filters, "episode_ids": list(self.episode_ids), "judged": self.judged}  # fmt: skip


class OfflineJudge:
    """Stand-in for a VLM judge: the instruction's source detected inside the target's box in the final frame."""

    stand_in = True

    def __call__(self, final_rgb: np.ndarray, instruction: str) -> bool:
        g = ground_instruction(instruction)
        found = ColorDetector().detect(final_rgb, (g.source, g.target))
        src, tgt = found[g.source], found[g.target]
        if not (src.visible and tgt.visible):
            return False
        u0, v0, u1, v1 = tgt.box
        return bool(u0 <= src.center[0] <= u1 and v0 <= src.center[1] <= v1)


class VLMJudge:
    stand_in = False

    def __init__(self, client) -> None:
        self.client = client

    def __call__(self, final_rgb: np.ndarray, instruction: str) -> bool:
        reply = self.client.complete(JUDGE_PROMPT.format(instruction=instruction), final_rgb, call="judge",
                                     prompt_version=JUDGE_PROMPT_VERSION, instruction=instruction)  # fmt: skip
        word = reply.text.strip().lower().lstrip("*\"' ").split()[:1]
        return bool(word) and word[0].startswith("yes")


def episode_key(row: dict) -> tuple:
    """An episode's identity: its batch, layout label and sampling seed (a batch runs each pair once); the
    storage id for an episode run outside a batch."""
    if row.get("batch_id"):
        return (row["batch_id"], row["label"], row["sample_seed"])
    return ("", row["episode_id"], 0)


def select_episodes(
    store,
    *,
    rule: str = "sim_success",
    version: int | None = None,
    rounds: list[int] | None = None,
    tasks: list[str] | None = None,
    split: str | None = None,
    batches: list[str] | None = None,
    judge: Callable[[np.ndarray, str], bool] | None = None,
) -> Selection:
    if rule not in RULES:
        raise ValueError(f"unknown selection rule {rule!r}; rules: {', '.join(RULES)}")
    table = store.episodes(version, frames=rule == "vlm_judge")  # only the judge looks at the final frame
    pinned = store.version() if version is None else version
    rows = table.to_pylist()
    if rounds is not None:
        rows = [r for r in rows if r["round"] in rounds]
    if tasks is not None:
        rows = [r for r in rows if r["task"] in tasks]
    if split is not None:
        rows = [r for r in rows if r["split"] == split]
    if batches is not None:  # a flywheel round's own collection batches, whatever else the store holds
        rows = [r for r in rows if r["batch_id"] in batches]
    judged = None
    if rule == "sim_success":
        keep = [r for r in rows if r["success"]]
    elif rule == "all":
        keep = rows
    elif rule == "verifier_complete":
        keep = [r for r in rows if r["verifier_complete"]]
    else:
        judge = judge or OfflineJudge()
        judged = {
            r["episode_id"]: bool(r["final_frame_png"]) and judge(decode_png(r["final_frame_png"]), r["instruction"])
            for r in rows
        }
        keep = [r for r in rows if judged[r["episode_id"]]]
    keep = sorted(keep, key=episode_key)
    ids = tuple(r["episode_id"] for r in keep)
    filters = {"rounds": rounds, "tasks": tasks, "split": split,
               "judge": None if judge is None else type(judge).__name__}  # fmt: skip
    if batches is not None:
        filters["batches"] = sorted(batches)
    # Named by what it holds, not by the store version it was read at: episodes never change once written, so
    # the same episodes selected after another experiment appended to the store are the same selection (and
    # everything downstream of it stays cached). The version is still pinned in the Selection for reading.
    # Episodes are named by what decides them, not by their storage ids (random per execution): a round resumed
    # after a kill, whose episodes re-ran, selects the same selection as an uninterrupted run, and in the same
    # order, so its dataset, fine-tune and checkpoint ids match too.
    selection_id = content_hash({"rule": rule, "filters": filters, "episodes": [episode_key(r) for r in keep]})
    return Selection(selection_id, pinned, rule, filters, ids, judged)


def load_selection(path: str | Path) -> tuple[Selection, str]:
    """A selection written by the select step (selections/<id>.json), and the store it was read from."""
    payload = json.loads(Path(path).read_text())
    return Selection(payload["selection_id"], payload["store_version"], payload["rule"], payload["filters"],
                     tuple(payload["episode_ids"]), payload.get("judged")), payload["store"]  # fmt: skip
