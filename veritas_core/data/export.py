"""Materialisation: a selection of stored episodes becomes a LeRobot v3 dataset (the paper's D_auto, Eq. 4).

The dataset is named by the selection and its recipe (`<root>/lerobot/auto-<id>`) and built once
(`staging.build_once`: in a hidden folder, finalized, read back, renamed into place), so a killed export leaves no
dataset under the final name, a re-run reuses a complete one, and two processes asking at once build it once.
Its features are the generator's inputs: proprioception, and `observation.environment_state` recomputed from the
stored camera frames with the encoder saved beside the checkpoint, so the data matches what that policy reads at
run time; actions are the executed ones, or those denoised (`flywheel.action_labels`); the instruction is each
frame's `task`. LeRobot pain points (../shared/ANCHORS.md) made impossible or loud here: half-written datasets,
`create()` on an existing folder (never called on the final name; anything incomplete at that name is an error), a
format drift (the result is re-opened with `LeRobotDataset` and its codebase version checked before it is
published).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from veritas_core.data.lerobot_io import (
    IMAGE_KEY,
    IMAGE_MODES,
    image_mode,
    is_dataset,
    read_episodes,
    read_frames,
    write_dataset,
)
from veritas_core.dataset_format import ACTION, FPS, IDLE_TAIL, OBS_ENV_STATE, OBS_STATE, Demo, PolicyLayout
from veritas_core.generators.features import FeatureEncoder
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png
from veritas_core.staging import build_once

LINEAGE_FILE = "veritas_export.json"

CARD_FILE = "README.md"  # where LeRobot datasets on the Hub keep their card
# What D_auto's action column holds. "executed": the sampled actions as the robot ran them. "denoised": the same
# motion without the sampler's step-to-step noise (see denoised_actions), which behaviour cloning would otherwise
# learn as signal and add to its own on the next sample. "chosen": the verifier's choice at every decision, whole:
# each decision becomes an episode of its own, the chosen chunk's actions (jaw snapped) on the frames it ran
# from (see chosen_chunks), so the policy learns the chunk the verifier picked from the frame it was picked at,
# never a chunk stitched from two decisions' heads.
ACTION_LABELS = ("executed", "denoised", "chosen")
# Centred moving-average window (steps) of the denoised motion deltas: iid noise shrinks by sqrt(5), while a
# phase of the task (approach, descend, lift, carry) lasts longer than 5 steps, so the motion itself survives.
DENOISE_WINDOW = 5
GRIPPER = 6  # action column of the jaw command: 1 open, 0 closed (what the scripted experts send)


class ExportError(RuntimeError):
    pass


def export_record(dataset: Path) -> dict:
    """What an export here recorded beside the dataset (its selection, mix, encoder); {} for a dataset made
    elsewhere."""
    path = Path(dataset) / LINEAGE_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def training_length(episode: dict) -> int:
    """The steps of a stored episode worth cloning: a success up to IDLE_TAIL steps after it first held, as the
    demonstrations end IDLE_TAIL steps after the expert is done. Without the cut, half of a verified success's
    frames are the policy wandering after the task was done (episodes run to the step limit), which nothing in
    pretraining shows and which BC would then teach; other episodes are kept whole."""
    first = episode.get("first_success_step")
    if episode.get("success") and first is not None:
        return min(int(episode["length"]), int(first) + IDLE_TAIL)
    return int(episode["length"])


def denoised_actions(actions: np.ndarray) -> np.ndarray:
    """An episode's executed actions with the sampling noise taken out, for cloning.

    A flow-matching policy's samples carry per-step noise the demonstrations never had: on the embedded
    generalist, droll's step-to-step spread is 0.022 in D_auto against 0.003 in the demonstrations, and a third
    of its jaw commands sit between open and closed (the fingers' position target, so a half-closed grasp). The
    six motion deltas are averaged over a centred DENOISE_WINDOW (shrinking at the episode's ends, so the summed
    displacement is nearly the executed one) and the jaw command is snapped to open or closed at 0.5."""
    actions = np.asarray(actions, dtype=np.float64)
    out = actions.copy()
    half = DENOISE_WINDOW // 2
    for t in range(len(actions)):
        out[t, :GRIPPER] = actions[max(0, t - half) : t + half + 1, :GRIPPER].mean(axis=0)
    out[:, GRIPPER] = (actions[:, GRIPPER] >= 0.5).astype(np.float64)
    return out


def chosen_chunks(rows: list[dict]) -> list[tuple[int, np.ndarray]]:
    """(first row, actions) per decision of an episode's step rows: the candidate the verifier chose, whole (cut at
    the rows there are), jaw snapped to open or closed. The decision's first
    steps ran it, so its frames are the states it was chosen for; the steps past the execution horizon are what
    the chosen plan does next from where its executed head left the arm."""
    out = []
    for i, row in enumerate(rows):
        if row.get("candidates") is None:
            continue
        candidates = np.asarray(row["candidates"], dtype=np.float64)
        whole = candidates[int(row["chosen"])].reshape(-1, len(row["action"]))
        chunk = whole[: len(rows) - i].copy()
        # a chunk cut short by the episode's end would be padded with copies of its last action (LeRobot pads a
        # target past an episode's end that way): teaching the policy to stop mid-motion
        if len(chunk) < max(1, len(whole) // 2):
            continue
        chunk[:, GRIPPER] = (chunk[:, GRIPPER] >= 0.5).astype(np.float64)
        out.append((i, chunk))
    return out


def auto_dataset_name(selection_id: str, images: str = "none", actions: str = "executed",
                      camera_state_keys: tuple[str, ...] | None = None,
                      layout: PolicyLayout | None = None) -> str:  # fmt: skip
    """Named by the selection and by how its episodes are cut and labelled: a dataset exported under another rule
    is never reused for this one. `camera_state_keys`: a camera-and-state dataset's image keys; `layout`: a
    policy's own frame size and state and action order (the identity keys nothing)."""
    recipe = {"selection": selection_id, "idle_tail": IDLE_TAIL}
    if actions != "executed":  # executed datasets keep the names they had before labels were a choice
        recipe |= {"actions": actions, "window": DENOISE_WINDOW}
    if camera_state_keys is not None:  # the datasets with the project's environment state keep their names
        recipe |= {"camera_state": list(camera_state_keys)}
    if layout is not None and not layout.identity:
        recipe |= {"layout": layout.to_dict()}
    recipe = content_hash(recipe)
    return f"auto-{recipe}" + ("" if images == "none" else f"-{images}")


def export_lerobot(store, selection, encoder: FeatureEncoder | None, root: Path, *, repo_prefix: str = "local",
                   images: str = "none", actions: str = "executed", image_keys: tuple[str, ...] = (IMAGE_KEY,),
                   layout: PolicyLayout | None = None) -> Path:  # fmt: skip
    """The LeRobot dataset of `selection` (a `selection.Selection`), built once and reused; `actions` is one of
    ACTION_LABELS. Without an `encoder` it holds camera, state and action only (no project environment state,
    no encoder to ship beside it): what a policy trained elsewhere on a camera and proprioception reads, its
    frame under each of `image_keys`, in its `layout` (frame size, state and action components: generator.features)."""
    if images not in IMAGE_MODES:
        raise ExportError(f"unknown image mode {images!r}; modes: {', '.join(IMAGE_MODES)}")
    if encoder is None and images == "none":
        raise ExportError("a dataset without the environment state needs the camera: images image or video")
    if actions not in ACTION_LABELS:
        raise ExportError(f"unknown action labels {actions!r}; labels: {', '.join(ACTION_LABELS)}")
    if not selection.episode_ids:
        raise ExportError(
            f"selection {selection.selection_id} ({selection.rule}) holds no episodes: nothing to train on"
        )
    layout = layout or PolicyLayout()
    if encoder is not None and not layout.identity:
        raise ExportError("a policy layout (generator.features) is for a camera-and-state policy: the project's "
                          "environment state is computed from the suite as it records")  # fmt: skip
    keys = tuple(image_keys) if images != "none" else ()
    name = auto_dataset_name(selection.selection_id, images, actions, keys if encoder is None else None, layout)
    final = Path(root) / "lerobot" / name
    repo_id = f"{repo_prefix}/{name}"
    env_dim = encoder.dim if encoder is not None else None

    def build(target: Path) -> None:
        demos, frames = _selected_episodes(store, selection, encoder, images, actions)
        if not layout.identity:  # the policy's own frame size and component order
            demos = [replace(d, states=layout.policy_state(d.states), actions=layout.policy_action(d.actions))
                     for d in demos]  # fmt: skip
            frames = [None if f is None else [layout.policy_frame(image) for image in f] for f in frames]
        lineage = {"selection": selection.to_dict() | {"judged": None}, "store": str(store.root),
                   "encoder": encoder.to_dict() if encoder is not None else None, "images": images,
                   "actions": actions}  # fmt: skip
        if not layout.identity:
            lineage["layout"] = layout.to_dict()
        if encoder is None or (keys and keys != (IMAGE_KEY,)):
            lineage["image_keys"] = list(keys)
        rows = {r["episode_id"]: r for r in store.episodes(selection.store_version, frames=False).to_pylist()}
        card = dataset_card(repo_id, demos, [rows[i] for i in selection.episode_ids], selection, env_dim,
                            images, actions, frames[0][0].shape if images != "none" else None, keys,
                            layout)  # fmt: skip
        files = {LINEAGE_FILE: json.dumps(lineage, indent=2).encode(), CARD_FILE: card.encode()}
        write_dataset(target, demos, repo_id, env_dim, frames=frames if images != "none" else None, mode=images,
                      files=files, image_keys=keys or (IMAGE_KEY,), state_names=layout.state,
                      action_names=layout.action)  # fmt: skip

    build_once(final, build, complete=is_dataset)
    return final


def dataset_card(repo_id: str, demos: list[Demo], rows: list[dict], selection, env_dim: int | None, images: str,
                 actions: str, image_shape: tuple | None, image_keys: tuple[str, ...] = (IMAGE_KEY,),
                 layout: PolicyLayout | None = None) -> str:  # fmt: skip
    """The dataset's README.md, as a LeRobot dataset on the Hub carries one: its features with shapes, the rate,
    the camera, where its episodes come from (rounds, splits, checkpoints, the selection rule, the store version),
    and the policy settings its short episodes allow (a chunk longer than an episode leaves nothing to train on)."""
    from collections import Counter

    lengths = sorted(len(d.actions) for d in demos)
    shortest, median = lengths[0], lengths[len(lengths) // 2]
    layout = layout or PolicyLayout()
    state_what, action_what = ", ".join(layout.state), ", ".join(layout.action)
    if layout.identity:
        state_what = "end-effector position (3), orientation (3), jaw opening (1)"
        action_what = "end-effector motion deltas (6), jaw command (1)"
    features = [(OBS_STATE, "float32", f"({len(layout.state)},)", state_what),
                (OBS_ENV_STATE, "float32", f"({env_dim},)", "the camera's object detections, computed by the "
                 "encoder saved beside the checkpoint (a policy that reads only camera and state ignores it)"),
                (ACTION, "float32", f"({len(layout.action)},)", f"{action_what}; {actions}")]  # fmt: skip
    if env_dim is None:  # camera, state and action only
        features = [f for f in features if f[0] != OBS_ENV_STATE]
    if image_shape is not None:
        features += [(key, images, str(tuple(image_shape)), "the front camera, RGB") for key in image_keys]
    where = Counter((r.get("split"), r.get("round"), r.get("checkpoint_id")) for r in rows)
    chunk = max(1, min(shortest - 1, 50))
    if actions == "chosen":
        fits = [f"Each episode is one decision: the {lengths[-1]}-step chunk the verifier chose and the frames it ran "
                f"from. A policy that predicts at most {lengths[-1]} actions from a frame fits it (the embedded "
                "veritas_flow policy's chunk); a longer horizon would train on padding.", ""]  # fmt: skip
    else:
        fits = [f"At {FPS} Hz an episode holds {shortest} to {lengths[-1]} frames, so an action chunk must be shorter "
                f"than {shortest} frames: ACT's default chunk of 100 would leave no frame to train on. For example:",
                "",
                f"- ACT: `--policy.chunk_size={chunk} --policy.n_action_steps={min(chunk, 8)}`",
                "- diffusion: `--policy.horizon=16 --policy.n_action_steps=8 --policy.drop_n_last_frames=7` (the "
                "defaults)"]  # fmt: skip
    lines = [
        f"# {repo_id}", "",
        f"A LeRobot v3 dataset exported by VERITAS flywheel: {len(demos)} episodes, {sum(lengths)} frames at "
        f"{FPS} Hz (episode length {shortest} to {lengths[-1]}, median {median}).", "",
        "## Features", "", "| feature | dtype | shape | what |", "|---|---|---|---|",
        *(f"| `{name}` | {dtype} | {shape} | {what} |" for name, dtype, shape, what in features), "",
        "## Where the episodes come from", "",
        f"Selection `{selection.selection_id}` by rule `{selection.rule}` at store version {selection.store_version}; "
        f"filters {json.dumps(selection.filters, sort_keys=True)}.", "",
        "| split | round | checkpoint | episodes |", "|---|---|---|---|",
        *(f"| {split} | {rnd} | {ckpt} | {n} |" for (split, rnd, ckpt), n in sorted(where.items(), key=str)), "",
        "Only `train` episodes (the collection layouts) are fit to train on; `eval` and `test` episodes are the "
        "layouts policies are judged on.", "",
        "## Policy settings that fit", "", *fits,
        "- train offline: `--dataset.repo_id=" + repo_id + " --dataset.root=<this folder> --policy.push_to_hub=false`",
        "",
    ]  # fmt: skip
    return "\n".join(lines)


def _selected_episodes(store, selection, encoder: FeatureEncoder | None, images: str, actions: str):
    """The selection's episodes as Demos (cut by training_length, labelled by `actions`), with their frames."""
    episodes = {r["episode_id"]: r for r in store.episodes(selection.store_version, frames=False).to_pylist()}
    steps = store.steps(list(selection.episode_ids), selection.store_version).to_pylist()
    by_episode: dict[str, list[dict]] = {}
    for row in steps:
        by_episode.setdefault(row["episode_id"], []).append(row)
    demos, frames = [], []
    for episode_id in selection.episode_ids:
        ep, rows = episodes[episode_id], by_episode.get(episode_id, [])
        if len(rows) != ep["length"]:
            raise ExportError(f"episode {episode_id}: {len(rows)} step rows for length {ep['length']}")
        rows = rows[: training_length(ep)]
        rgb = [decode_png(r["frame_png"]) for r in rows]
        states = np.array([r["state"] for r in rows])
        env_states = np.zeros((len(rows), 0)) if encoder is None else np.stack([
            encoder.environment_state(image, ep["instruction"], np.asarray(r["state"][:3]))
            for image, r in zip(rgb, rows, strict=True)
        ])  # fmt: skip
        executed = np.array([r["action"] for r in rows])
        if actions == "chosen":
            for start, chunk in chosen_chunks(rows):
                span = slice(start, start + len(chunk))
                demos.append(Demo(ep["task"], ep["instruction"], ep["seed"] or 0, states[span], env_states[span],
                                  chunk))  # fmt: skip
                frames.append(rgb[span] if images != "none" else None)
            continue
        labels = denoised_actions(executed) if actions == "denoised" else executed
        demos.append(Demo(ep["task"], ep["instruction"], ep["seed"] or 0, states, env_states, labels))
        frames.append(rgb if images != "none" else None)
    return demos, frames


def mix_with_pretraining(auto: Path, pretraining: Path, fraction: float, root: Path, *, seed: int = 0) -> Path:
    """D_auto plus whole pretraining episodes, drawn at random until they make up `fraction` of the frames
    (the rest is D_auto, all of it): `<root>/lerobot/mix-<id>`, built once and reused. Why whole episodes and
    a frame share: lerobot-train samples frames uniformly, so the frame share is the share of gradient steps.
    When D_auto carries the camera frame, so does the mix, in D_auto's image mode, the pretraining episodes' frames
    with them: a camera policy trains on every frame it is given."""
    if not 0 < fraction < 1:
        raise ExportError(f"finetune.mix_pretrain_fraction must be in (0, 1) to mix, got {fraction}")
    auto, pretraining = Path(auto).resolve(), Path(pretraining).resolve()
    for path in (auto, pretraining):
        if not is_dataset(path):
            raise ExportError(f"{path} is not a finalized LeRobot dataset")
    mode = image_mode(auto)
    if mode != "none" and image_mode(pretraining) == "none":
        raise ExportError(f"{auto.name} carries {IMAGE_KEY} and {pretraining.name} does not: a camera policy cannot "
                          "train on the mix; pretrain on demonstrations with frames, or set "
                          "finetune.mix_pretrain_fraction=0")  # fmt: skip
    mix_id = content_hash({"auto": auto.name, "pretraining": pretraining.name, "fraction": fraction, "seed": seed})
    final = Path(root) / "lerobot" / f"mix-{mix_id}"

    def build(target: Path) -> None:
        own, theirs = read_episodes(auto), read_episodes(pretraining)
        ours_dim, theirs_dim = own[0].env_states.shape[1], theirs[0].env_states.shape[1]
        if ours_dim != theirs_dim:
            raise ExportError(f"{auto.name} and {pretraining.name} encode the environment differently "
                              f"({ours_dim} vs {theirs_dim} features)")  # fmt: skip
        want = fraction / (1 - fraction) * sum(len(e.actions) for e in own)
        picked, frames = [], 0
        for i in np.random.default_rng(seed).permutation(len(theirs)):
            if frames >= want:
                break
            picked.append(int(i))
            frames += len(theirs[i].actions)
        images = None
        if mode != "none":
            theirs_images = read_frames(pretraining)
            images = read_frames(auto) + [theirs_images[i] for i in picked]
        export = json.loads((auto / LINEAGE_FILE).read_text()) if (auto / LINEAGE_FILE).is_file() else {}
        lineage = export | {"mix": {"auto": str(auto), "pretraining": str(pretraining), "fraction": fraction,
                                    "seed": seed, "auto_episodes": len(own), "pretraining_episodes": len(picked),
                                    "pretraining_frames": frames, "exhausted": frames < want}}  # fmt: skip
        episodes = own + [theirs[i] for i in picked]
        write_dataset(target, episodes, f"local/{final.name}", own[0].env_states.shape[1], frames=images, mode=mode,
                      files={LINEAGE_FILE: json.dumps(lineage, indent=2).encode()})  # fmt: skip

    build_once(final, build, complete=is_dataset)
    return final
