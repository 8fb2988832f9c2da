"""SimplerEnv's four WidowX/Bridge tasks on our table: instructions, success tolerances and layouts.

Protocol (../shared/ANCHORS.md): 5 Hz control; 60 steps (120 for the eggplant); 24 fixed configurations per task,
12 positions x 2 source yaws (8 positions x 3 yaws for the eggplant); success when the source is over the target
within the target's half bbox diagonal + 3 mm in xy and within 2 cm (6 cm for the basket) in z, released, and for
carrot and cube touching nothing but the target and the robot. Here "within z" is measured from the surface the
source rests on (the plate top, the basket floor), the same quantity SimplerEnv measures from object centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TaskSpec:
    name: str
    instruction: str
    source: str
    target: str
    max_steps: int
    z_tolerance: float
    require_contact: bool  # source must touch only the target and the robot (carrot, cube)
    support_z: float  # height above the target's body origin of the surface a placed source rests on
    n_positions: int
    source_yaws: tuple[float, ...]

    @property
    def n_fixed_layouts(self) -> int:
        return self.n_positions * len(self.source_yaws)


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec("spoon_on_towel", "put the spoon on the towel", "spoon", "towel", 60, 0.02, False, 0.003,
                 12, (0.0, np.pi / 2)),
        TaskSpec("carrot_on_plate", "put carrot on plate", "carrot", "plate", 60, 0.02, True, 0.006,
                 12, (0.0, np.pi / 2)),
        TaskSpec("stack_cube", "stack the green block on the yellow block", "green_cube", "yellow_cube", 60, 0.02,
                 True, 0.015, 12, (0.0, np.pi / 2)),
        TaskSpec("eggplant_in_basket", "put eggplant into yellow basket", "eggplant", "basket", 120, 0.06, False,
                 0.006, 8, (0.0, np.pi / 3, 2 * np.pi / 3)),
    ]
}  # fmt: skip
