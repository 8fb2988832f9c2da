"""Instruction grounding: which known objects an instruction names, in the order it names them.

Pick-and-place instructions name the object to move first and where to put it second ("put carrot on plate",
"stack the green block on the yellow block"). The embedded stack reads them with a phrase lexicon of the suite's
objects, the offline stand-in for the open-vocabulary grounding a VLM or a text-prompted detector does. The policy's
features and the offline trace planner both use it, so a policy never sees distractors it would have to learn to
ignore from a few dozen demonstrations (measured: with all eight objects in its input a regressor's held-out error
on the next action was above the action variance at 20 demos per task; with the two named ones, 4x lower).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

# Longest phrases first wins at a position: "yellow block" before a bare colour word.
OBJECT_PHRASES: dict[str, tuple[str, ...]] = {
    "carrot": ("carrot",),
    "plate": ("plate", "dish"),
    "spoon": ("spoon",),
    "towel": ("towel", "cloth"),
    "green_cube": ("green block", "green cube"),
    "yellow_cube": ("yellow block", "yellow cube"),
    "eggplant": ("eggplant", "aubergine"),
    "basket": ("basket",),
}


class GroundingError(ValueError):
    """The instruction does not name a source and a target among the known objects."""


@dataclass(frozen=True)
class GroundedInstruction:
    instruction: str
    source: str  # the object to move
    target: str  # where it goes


def mentioned_objects(instruction: str, phrases: dict[str, tuple[str, ...]] = OBJECT_PHRASES) -> list[str]:
    """Known objects named in `instruction`, in order of first mention, each once."""
    text = " " + " ".join(re.findall(r"[a-z]+", instruction.lower())) + " "
    first: dict[str, int] = {}
    for name, options in phrases.items():
        for phrase in options:
            at = text.find(f" {phrase} ")
            if at >= 0 and (name not in first or at < first[name]):
                first[name] = at
    return sorted(first, key=first.__getitem__)


def ground_instruction(instruction: str, phrases: dict[str, tuple[str, ...]] = OBJECT_PHRASES) -> GroundedInstruction:
    named = mentioned_objects(instruction, phrases)
    if len(named) < 2:
        known = ", ".join(p for options in phrases.values() for p in options)
        raise GroundingError(
            f"instruction {instruction!r} names {len(named)} known object(s) ({', '.join(named) or 'none'}); "
            f"it needs the object to move and where to put it, from: {known}"
        )
    return GroundedInstruction(instruction, named[0], named[1])
