"""Why episodes fail, from what every episode row records (the simulator's own metrics after the episode):
so that a table can show which failures steering or fine-tuning removed, not only how many.

Kinds, first match wins: `success`; `physics` (the simulation went unstable); `object_lost` (an object left the
table, usually flung); `success_lost` (the task held at some step and not at the end: knocked off, dragged);
`wrong_object` (SimplerEnv's moved_wrong_obj: an object other than the source moved over 3 cm and more than the
source; the target counts, so a shoved basket is one, and `veritas experiment grounding-check` tells the two apart
on camera); `missed_grasp` (never grasped by both pads); then, grasped but not on the target at the end:
`timeout` (still held when the episode ran out), `misplaced` (released within MISPLACED_M of the target's centre:
beside it or on its edge), `dropped` (released farther away: lost on the way). Rows recorded before the store
kept `held_at_end` and `final_target_distance_m` cannot tell these three apart and count as `not_placed`.
"""

from __future__ import annotations

from collections import Counter

KINDS = (
    "success",
    "physics",
    "object_lost",
    "success_lost",
    "wrong_object",
    "missed_grasp",
    "timeout",
    "misplaced",
    "dropped",
    "not_placed",
)
# Released this close to the target's centre (metres, xy): a placement that missed, not a drop in transit. The
# largest target (the towel) reaches about 9 cm from its centre to a corner.
MISPLACED_M = 0.10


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
    if row.get("held_at_end"):
        return "timeout"
    distance = row.get("final_target_distance_m")
    if distance is None or distance != distance:  # not recorded (older rows), or NaN from a null column
        return "not_placed"
    return "misplaced" if distance <= MISPLACED_M else "dropped"


def taxonomy(rows: list[dict]) -> dict[str, dict[str, int]]:
    """task (and "overall") -> kind -> episodes, every kind present (zeros included)."""
    out: dict[str, Counter] = {}
    for row in rows:
        kind = failure_kind(row)
        for key in (row["task"], "overall"):
            out.setdefault(key, Counter())[kind] += 1
    return {task: {k: counts.get(k, 0) for k in KINDS} for task, counts in out.items()}
