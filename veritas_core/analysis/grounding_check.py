"""Which objects a scene policy attends to on logged frames, and where its arm went: is a wrong-object ending a
grounding failure (the instruction's object not picked) or a motion failure (picked, and the arm goes elsewhere)?

veritas_flow's scene encoder (pretrain.observation: scene) picks, for each role (what to move, where to put it), a
softmax over the detector's object slots; that choice is all of its grounding. Here it is read back on the frames a
rollout logged (the store keeps each step's camera frame and proprioception), at the first steps of each episode's
decisions, for any checkpoints on the same frames, grouped by how the episode ended. Where the arm went is read
from the same log: the end effector's pixel path (proprioception through the camera model) against the objects
the detector finds in the episode's first frame. Reads no simulator state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from veritas_core.analysis.stats import clopper_pearson
from veritas_core.analysis.taxonomy import failure_kind
from veritas_core.envs.base import Observation
from veritas_core.envs.tabletop.corpus import task_spec
from veritas_core.envs.tabletop.scene import OBJECTS, TCP_TO_TIP
from veritas_core.generators.features import SCENE_CLASSES
from veritas_core.images import decode_png
from veritas_core.perception.color_detector import detect_objects

# Within this many pixels of the source's centroid (128 px frames: about 2 cm at the table's centre), the path
# counts as having reached it.
REACHED_PX = 4.0
# A source with a distractor's centroid this close in the first frame (about 6 cm at the table's centre) sits in
# clutter: the jaws closing on it can catch the distractor.
CLUTTER_PX = 12.0
# An object whose detected centroid moved this far between the first and the final frame was moved (about 3 cm at
# the table's centre: SimplerEnv's MOVED threshold).
MOVED_PX = 6.0
# The end effector's pixel point counts as over a distractor when inside the detector's box grown by this margin.
OVER_BOX_PX = 2.0


def _steps_of(store, episodes: list[dict], columns: list[str], chunk: int = 50):
    """(episode, its step rows in t order) for each episode, read `chunk` episodes per store call: a call scans
    the steps table once (about a second here), so one per episode made a 200-episode check take minutes."""
    for start in range(0, len(episodes), chunk):
        part = episodes[start : start + chunk]
        rows = store.steps([e["episode_id"] for e in part], columns=columns).to_pylist()
        by_episode: dict[str, list[dict]] = {}
        for row in rows:
            by_episode.setdefault(row["episode_id"], []).append(row)
        for episode in part:
            yield episode, by_episode.get(episode["episode_id"], [])


def _ending(episode: dict) -> str:
    return "wrong_object" if failure_kind(episode) == "wrong_object" else "other"


def _first_frame_detections(steps: list[dict]) -> dict:
    """The detector's objects in an episode's first logged frame (its steps in t order)."""
    return detect_objects(decode_png(steps[0]["frame_png"]))


def slot_attention(generator, rgb: np.ndarray, state: np.ndarray, instruction: str) -> np.ndarray:
    """(2, slots) attention weights of the source and target roles of a scene policy on one frame."""
    import torch

    policy = generator.policy
    if getattr(policy, "scene", None) is None:
        raise ValueError(f"{generator.checkpoint} has no slot attention: only a veritas_flow scene policy "
                         "(pretrain.observation: scene) picks objects by slot")  # fmt: skip
    observation = Observation(0, np.asarray(state, dtype=np.float32), {}, rgb)
    with torch.no_grad():
        batch = generator.preprocessor(generator._frame(observation, instruction))
        _, logits = policy._condition_and_grounding(batch)
    return logits[0].softmax(-1).numpy()


def attention_check(store, episodes: list[dict], checkpoints: dict[str, Path], *, decisions: int = 6) -> dict:
    """For each checkpoint: at the first step of each of the first `decisions` decisions of each episode, does the
    source role's top slot name the task's source (and the target role's its target)? Grouped by the episode's
    ending (`wrong_object` or any other), with the mean weight on the right source slot."""
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator  # lazy: it imports torch (import cost)

    generators = {name: LeRobotGenerator(path) for name, path in checkpoints.items()}
    counts: dict[str, dict[str, dict[str, float]]] = {
        name: {g: {"decisions": 0, "source_right": 0, "target_right": 0, "source_weight": 0.0}
               for g in ("wrong_object", "other")} for name in generators
    }  # fmt: skip
    for episode, steps in _steps_of(store, episodes, ["decision", "state", "frame_png"]):
        group = _ending(episode)
        spec = task_spec(episode["task"])
        source, target = SCENE_CLASSES.index(spec.source), SCENE_CLASSES.index(spec.target)
        firsts: dict[int, dict] = {}
        for step in steps:
            firsts.setdefault(step["decision"], step)
        frames = [(decode_png(s["frame_png"]), s["state"]) for s in list(firsts.values())[:decisions]]
        for name, generator in generators.items():
            c = counts[name][group]
            for rgb, state in frames:
                weights = slot_attention(generator, rgb, state, episode["instruction"])
                c["decisions"] += 1
                c["source_right"] += int(weights[0].argmax() == source)
                c["target_right"] += int(weights[1].argmax() == target)
                c["source_weight"] += float(weights[0, source])
    ended = [_ending(e) for e in episodes]
    report = {}
    for name, groups in counts.items():
        report[name] = {}
        for group, c in groups.items():
            n = c["decisions"]
            report[name][group] = {
                "episodes": ended.count(group),
                "decisions": n,
                "source_right": c["source_right"] / n if n else None,
                "target_right": c["target_right"] / n if n else None,
                "mean_source_weight": c["source_weight"] / n if n else None,
            }
    never_grasped = [e for e, g in zip(episodes, ended, strict=True) if g == "wrong_object" and not e.get("grasped")]
    return {"episodes": len(episodes),
            "decisions_per_episode": decisions, "attention": report,
            "wrong_object_never_grasped": len(never_grasped)}  # fmt: skip


def reach_check(store, episodes: list[dict]) -> dict:
    """How close the end effector's pixel path came to the task's source, and to the nearest distractor (an object
    in view that is neither source nor target), as found by the detector in the episode's first frame; per ending
    (`wrong_object` or any other): median closest approach in pixels, and the share of episodes that came within
    REACHED_PX of the source."""
    per_group: dict[str, dict[str, list[float]]] = {}
    for episode, steps in _steps_of(store, episodes, ["ee_px", "frame_png"]):
        group = _ending(episode)
        spec = task_spec(episode["task"])
        if not steps:
            continue
        detections = _first_frame_detections(steps)
        path = np.array([s["ee_px"] for s in steps], dtype=float).reshape(len(steps), -1)[:, :2]

        def closest(name: str, path=path, detections=detections) -> float:
            return float(np.nanmin(np.linalg.norm(path - detections[name].centroid, axis=1)))

        source = detections.get(spec.source)
        if source is None or not source.visible:
            continue
        others = [n for n, d in detections.items() if d.visible and n not in (spec.source, spec.target)]
        g = per_group.setdefault(group, {"source_px": [], "distractor_px": []})
        g["source_px"].append(closest(spec.source))
        if others:
            g["distractor_px"].append(min(closest(n) for n in others))
    return {
        group: {
            "episodes": len(g["source_px"]),
            "median_closest_to_source_px": float(np.median(g["source_px"])),
            "median_closest_to_distractor_px": float(np.median(g["distractor_px"])) if g["distractor_px"] else None,
            "reached_source": float(np.mean(np.array(g["source_px"]) <= REACHED_PX)),
        }
        for group, g in per_group.items()
    }


def clutter_check(store, episodes: list[dict]) -> dict:
    """Grasp and success rates of episodes whose source starts beside a distractor (a distractor's centroid within
    CLUTTER_PX of the source's in the first frame, by the detector) and of the rest; 95% Clopper-Pearson intervals."""
    split: dict[str, list[dict]] = {"near": [], "far": []}
    for episode, steps in _steps_of(store, episodes, ["frame_png"]):
        if not steps:
            continue
        spec = task_spec(episode["task"])
        detections = _first_frame_detections(steps)
        source = detections.get(spec.source)
        if source is None or not source.visible:
            continue
        gaps = [float(np.linalg.norm(d.centroid - source.centroid)) for n, d in detections.items()
                if d.visible and n not in (spec.source, spec.target)]  # fmt: skip
        split["near" if gaps and min(gaps) <= CLUTTER_PX else "far"].append(episode)
    out = {"threshold_px": CLUTTER_PX}
    for name, rows in split.items():
        n = len(rows)
        grasped, succeeded = sum(bool(r.get("grasped")) for r in rows), sum(bool(r["success"]) for r in rows)
        out[name] = {"episodes": n, "grasped": grasped / n if n else None,
                     "grasped_ci95": list(clopper_pearson(grasped, n)) if n else None,
                     "success": succeeded / n if n else None,
                     "wrong_object": sum(_ending(r) == "wrong_object" for r in rows)}  # fmt: skip
    return out


def sweep_check(store, episodes: list[dict]) -> dict:
    """Whether the arm came low over a distractor: per episode, the finger tips' lowest height (proprioception: the
    tool centre point's z less TCP_TO_TIP) at the steps whose end-effector pixel lies inside a distractor's box
    (first frame, grown by OVER_BOX_PX), against that object's top (its resting height in the object catalogue, a
    fixed fact of the suite like a real cell's object models). Per ending: episodes that passed over a distractor,
    the share of them whose tips went below its top (a sweep), and the median lowest clearance (tip minus top, cm).
    The pixel test ignores parallax: a point above the table projects away from the camera, by under 2 px at the
    objects' heights here, so the box margin covers it."""
    per_group: dict[str, dict[str, list[float]]] = {}
    for episode, steps in _steps_of(store, episodes, ["ee_px", "state", "frame_png"]):
        if not steps:
            continue
        spec = task_spec(episode["task"])
        detections = _first_frame_detections(steps)
        path = np.array([s["ee_px"] for s in steps], dtype=float).reshape(len(steps), -1)[:, :2]
        tip_z = np.array([s["state"][2] for s in steps], dtype=float) - TCP_TO_TIP
        clearances = []
        for name, d in detections.items():
            if not d.visible or name in (spec.source, spec.target) or name not in OBJECTS:
                continue
            u0, v0, u1, v1 = np.asarray(d.box, dtype=float) + OVER_BOX_PX * np.array([-1.0, -1.0, 1.0, 1.0])
            over = (path[:, 0] >= u0) & (path[:, 0] <= u1) & (path[:, 1] >= v0) & (path[:, 1] <= v1)
            if over.any():
                top = OBJECTS[name].rest_z + OBJECTS[name].half_height  # resting upright
                clearances.append(float(tip_z[over].min()) - top)
        g = per_group.setdefault(_ending(episode), {"episodes": [], "clearance": []})
        g["episodes"].append(1.0)
        if clearances:
            g["clearance"].append(min(clearances))
    out = {}
    for group, g in per_group.items():
        c = np.array(g["clearance"])
        out[group] = {
            "episodes": len(g["episodes"]),
            "passed_over_a_distractor": len(c),
            "swept_a_distractor": int((c < 0).sum()),
            "swept_share_of_passes": float((c < 0).mean()) if len(c) else None,
            "median_clearance_cm": float(np.median(c) * 100) if len(c) else None,
        }
    return out


def moved_check(store, episodes: list[dict]) -> dict:
    """Which object a `wrong_object` ending moved. SimplerEnv's moved_wrong_obj, which the taxonomy mirrors, counts
    every object but the source, the target included: an arm that shoves the basket without grasping the eggplant
    ends `wrong_object`. Here the detector compares each object's centroid in the first and the final frame; the
    object other than the source that moved most is the target or a distractor. Per ending: wrong-object endings by
    which moved most, and across all episodes, how many moved a distractor more than MOVED_PX (camera only)."""
    wrong = {"target": 0, "distractor": 0, "unseen": 0}
    distractor_moved = 0
    counted = 0
    for episode, steps in _steps_of(store, episodes, ["frame_png"]):
        if not steps or episode.get("final_frame_png") is None:
            continue
        counted += 1
        spec = task_spec(episode["task"])
        first = _first_frame_detections(steps)
        final = detect_objects(decode_png(episode["final_frame_png"]))
        moves = {name: float(np.linalg.norm(final[name].centroid - d.centroid)) for name, d in first.items()
                 if name != spec.source and d.visible and name in final and final[name].visible}  # fmt: skip
        distractors = [m for name, m in moves.items() if name != spec.target]
        distractor_moved += bool(distractors) and max(distractors) > MOVED_PX
        if _ending(episode) == "wrong_object":
            most = max(moves, key=moves.get) if moves else None
            wrong["unseen" if most is None else "target" if most == spec.target else "distractor"] += 1
    return {"episodes": counted, "threshold_px": MOVED_PX, "wrong_object_moved_most": wrong,
            "moved_a_distractor": distractor_moved}  # fmt: skip
