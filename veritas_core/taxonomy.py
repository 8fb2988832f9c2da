"""Why episodes fail, from what every episode row records (the simulator's own metrics after the episode):
so that a table can show which failures steering or fine-tuning removed, not only how many.

Kinds, first match wins: `success`; `physics` (the simulation went unstable); `object_lost` (an object left the
table, usually flung); `success_lost` (the task held at some step and not at the end: knocked off, dragged);
`wrong_object` (a distractor was moved more than the source); `missed_grasp` (never grasped by both pads);
`not_placed` (grasped, but not on the target at the end: dropped on the way or released beside it).
"""

from __future__ import annotations

from collections import Counter

KINDS = ("success", "physics", "object_lost", "success_lost", "wrong_object", "missed_grasp", "not_placed")


def failure_kind(row: dict) -> str:
    """The kind of one episode row (see the module docstring)."""
    if row["success"]:
        return "success"
    reason = row.get("failure_reason") or ""
    if reason.startswith("physics"):
        return "physics"
    if reason:
        return "object_lost"
    if row.get("first_success_step") is not None:
        return "success_lost"
    if row.get("moved_wrong_obj"):
        return "wrong_object"
    if not row.get("grasped"):
        return "missed_grasp"
    return "not_placed"


def taxonomy(rows: list[dict]) -> dict[str, dict[str, int]]:
    """task (and "overall") -> kind -> episodes, every kind present (zeros included)."""
    out: dict[str, Counter] = {}
    for row in rows:
        kind = failure_kind(row)
        for key in (row["task"], "overall"):
            out.setdefault(key, Counter())[kind] += 1
    return {task: {k: counts.get(k, 0) for k in KINDS} for task, counts in out.items()}
