"""A Bridge-like pretraining corpus over the scene's objects: every sensible (source, target) pick-and-place pair.

Bridge and Open X-Embodiment are many short tabletop tasks over a few dozen objects, each demonstrated a handful of
times with varied phrasings and operators; a generalist pretrained there sees the SimplerEnv evaluation tasks
rarely or never. This module is that family on our table: graspable sources (spoon, carrot, the two cubes, the
eggplant) onto the towel or the plate, into the basket, and one cube onto the other. Four of its pairs are the
SimplerEnv tasks, under the same names and with the same specs (`tasks.TASKS`); the other thirteen are new.

The success rule's per-pair numbers follow SimplerEnv's four: the basket's z tolerance is 6 cm (2 cm elsewhere),
the support surface is the target's top (the basket's floor), and a source placed on the plate or a cube must
touch nothing but the target and the robot (carrot on plate, stack cube), on the towel or in the basket it may.
"""

from __future__ import annotations

import zlib

import numpy as np

from veritas_core.envs.tabletop.tasks import TASKS, TaskSpec

SOURCES = ("spoon", "carrot", "green_cube", "yellow_cube", "eggplant")
TARGETS = ("towel", "plate", "basket", "yellow_cube", "green_cube")
SUPPORT_Z = {"towel": 0.003, "plate": 0.006, "basket": 0.006, "yellow_cube": 0.015, "green_cube": 0.015}
CUBES = ("green_cube", "yellow_cube")

# How a person names each object (every phrase is in perception/grounding.py's lexicon, so the offline planner,
# the stand-in for the VLM, grounds every phrasing).
NOUNS = {"spoon": ("spoon",), "carrot": ("carrot",), "green_cube": ("green block", "green cube"),
         "yellow_cube": ("yellow block", "yellow cube"), "eggplant": ("eggplant", "aubergine"),
         "towel": ("towel", "cloth"), "plate": ("plate", "dish"), "basket": ("basket", "yellow basket")}  # fmt: skip
ON_TEMPLATES = ("put the {s} on the {t}", "place the {s} on the {t}", "move the {s} onto the {t}",
                "pick up the {s} and put it on the {t}", "put {s} on {t}")  # fmt: skip
IN_TEMPLATES = ("put the {s} into the {t}", "place the {s} in the {t}", "drop the {s} into the {t}",
                "pick up the {s} and put it in the {t}", "put {s} into {t}")  # fmt: skip
STACK_TEMPLATES = ("stack the {s} on the {t}", "put the {s} on top of the {t}", "place the {s} on the {t}")


def pair_name(source: str, target: str) -> str:
    """The task name of a pair; the SimplerEnv tasks keep theirs (green block on yellow block is stack_cube)."""
    if (source, target) == ("green_cube", "yellow_cube"):
        return "stack_cube"
    return f"{source}_in_basket" if target == "basket" else f"{source}_on_{target}"


def _sensible(source: str, target: str) -> bool:
    # Cube onto cube only: a spoon or a carrot balanced on a 3 cm block is not a task anyone demonstrates.
    return source != target and (target not in CUBES or source in CUBES)


def _templates(target: str) -> tuple[str, ...]:
    return IN_TEMPLATES if target == "basket" else STACK_TEMPLATES if target in CUBES else ON_TEMPLATES


def _spec(source: str, target: str) -> TaskSpec:
    name = pair_name(source, target)
    if name in TASKS:
        return TASKS[name]
    basket = target == "basket"
    instruction = _templates(target)[0].format(s=NOUNS[source][0], t=NOUNS[target][0])
    return TaskSpec(name, instruction, source, target, 120 if basket else 60, 0.06 if basket else 0.02,
                    target in ("plate", *CUBES), SUPPORT_Z[target], 12, (0.0, np.pi / 2))  # fmt: skip


CORPUS: dict[str, TaskSpec] = {
    spec.name: spec for spec in (_spec(s, t) for s in SOURCES for t in TARGETS if _sensible(s, t))
}


def task_spec(name: str) -> TaskSpec:
    """The spec of an evaluation task or of a corpus pair."""
    spec = TASKS.get(name) or CORPUS.get(name)
    if spec is None:
        raise ValueError(f"unknown task {name!r}; evaluation tasks: {', '.join(TASKS)}; corpus pairs: "
                         f"{', '.join(n for n in CORPUS if n not in TASKS)}")  # fmt: skip
    return spec


def task_index(name: str) -> int:
    """A stable integer per task for layout seeds: the evaluation tasks keep their historical 0-3, so their fixed
    and random layouts do not change; a corpus pair's comes from its name."""
    if name in TASKS:
        return list(TASKS).index(name)
    return 100 + zlib.crc32(name.encode()) % 1_000_000


def phrasings(name: str) -> tuple[str, ...]:
    """Every phrasing of a task's instruction: templates x object names, the canonical instruction first.
    The SimplerEnv tasks' own instructions stay first, so an evaluation reads exactly what SimplerEnv's does."""
    spec = task_spec(name)
    s, t = spec.source, spec.target
    options = [tpl.format(s=sn, t=tn) for tpl in _templates(t) for sn in NOUNS[s] for tn in NOUNS[t]]
    return tuple(dict.fromkeys([spec.instruction, *options]))


def phrasing(name: str, seed: int) -> str:
    """One phrasing, chosen by `seed` (a demonstration's layout seed): several phrasings per pair over a corpus."""
    options = phrasings(name)
    return options[int(np.random.default_rng([seed, task_index(name), 23]).integers(len(options)))]
