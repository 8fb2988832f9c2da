"""Materialisation: a selection of stored episodes becomes a LeRobot v3 dataset (the paper's D_auto, Eq. 4).

The dataset is named by the selection id (`<root>/lerobot/auto-<selection_id>`), built in a hidden staging folder,
finalized (Parquet footers written, stats computed) and renamed into place, so a killed export leaves no dataset
under the final name and a re-run reuses a complete one. Its features are the generator's inputs: proprioception,
and `observation.environment_state` recomputed from the stored camera frames with the encoder saved beside the
checkpoint, so the data matches what that policy reads at run time; actions are the executed ones, or those
denoised (`flywheel.action_labels`); the instruction is each frame's `task`. LeRobot pain points
(../shared/ANCHORS.md) made impossible or loud here: half-written datasets (staging + rename), `create()` on an
existing folder (never called on the final name; a complete dataset is reused, anything else at that name is an
error), a format drift (the result is re-opened with `LeRobotDataset` and its codebase version checked before it
is returned).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.generators.demos import ACTION, FPS, IDLE_TAIL, OBS_ENV_STATE, OBS_STATE, Demo, dataset_features
from veritas_core.generators.features import FeatureEncoder
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png

LINEAGE_FILE = "veritas_export.json"
IMAGE_KEY = "observation.images.front"
# "none": the embedded policy's inputs only (smallest, what fine-tuning reads); "image": plus the camera frame per
# step as PNG inside the Parquet files; "video": plus the frames as one MP4 per episode (LeRobot's video mode),
# for policies that read images (SmolVLA, pi0, diffusion with a vision backbone) and for LeRobot's viewers.
IMAGE_MODES = ("none", "image", "video")
# What D_auto's action column holds. "executed": the sampled actions as the robot ran them. "denoised": the same
# motion without the sampler's step-to-step noise (see denoised_actions), which behaviour cloning would otherwise
# learn as signal and add to its own on the next sample.
ACTION_LABELS = ("executed", "denoised")
# Centred moving-average window (steps) of the denoised motion deltas: iid noise shrinks by sqrt(5), while a
# phase of the task (approach, descend, lift, carry) lasts longer than 5 steps, so the motion itself survives.
DENOISE_WINDOW = 5
GRIPPER = 6  # action column of the jaw command: 1 open, 0 closed (what the scripted experts send)


class ExportError(RuntimeError):
    pass


def write_dataset(episodes: list[Demo], root: Path, repo_id: str, env_state_dim: int, *,
                  frames: list[list[np.ndarray]] | None = None, mode: str = "none") -> Path:  # fmt: skip
    """`episodes` (with their camera frames in image/video mode) as a finalized LeRobot v3 dataset at `root`,
    built in a hidden staging folder and renamed into place."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if mode not in IMAGE_MODES:
        raise ExportError(f"unknown image mode {mode!r}; modes: {', '.join(IMAGE_MODES)}")
    if mode != "none" and frames is None:
        raise ExportError(f"image mode {mode!r} needs the camera frames")
    root = Path(root)
    features = dataset_features(env_state_dim)
    if mode != "none":
        h, w, c = frames[0][0].shape
        features[IMAGE_KEY] = {"dtype": mode, "shape": (h, w, c), "names": ["height", "width", "channels"]}
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}.")) / "dataset"
    try:
        dataset = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=staging,
                                        robot_type="veritas_tabletop_gripper", use_videos=mode == "video")  # fmt: skip
        for i, ep in enumerate(episodes):
            for t, (state, env_state, action) in enumerate(zip(ep.states, ep.env_states, ep.actions, strict=True)):
                frame = {OBS_STATE: state.astype(np.float32), OBS_ENV_STATE: env_state.astype(np.float32),
                         ACTION: action.astype(np.float32), "task": ep.instruction}  # fmt: skip
                if mode != "none":
                    frame[IMAGE_KEY] = frames[i][t]
                dataset.add_frame(frame)
            dataset.save_episode()
        dataset.finalize()
        staging.rename(root)
    finally:
        shutil.rmtree(staging.parent, ignore_errors=True)
    return root


def reuse_or_clear(final: Path) -> bool:
    """True when a finalized dataset is already at `final`; clears staging left by killed builds."""
    if (final / "meta" / "info.json").is_file():
        return True
    if final.exists():
        raise ExportError(f"{final} exists but is not a finalized LeRobot dataset; remove it to export again")
    for stale in final.parent.glob(f".{final.name}.*"):  # staging left by a killed export
        shutil.rmtree(stale, ignore_errors=True)
    return False


def _check_readback(final: Path, repo_id: str, episodes: int) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=final)
    if dataset.meta.info.codebase_version != "v3.0" or dataset.meta.total_episodes != episodes:
        shutil.rmtree(final, ignore_errors=True)
        raise ExportError(f"{final} did not read back as the expected LeRobot v3.0 dataset; removed")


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


def auto_dataset_name(selection_id: str, images: str = "none", actions: str = "executed") -> str:
    """Named by the selection and by how its episodes are cut and labelled: a dataset exported under another rule
    is never reused for this one."""
    recipe = {"selection": selection_id, "idle_tail": IDLE_TAIL}
    if actions != "executed":  # executed datasets keep the names they had before labels were a choice
        recipe |= {"actions": actions, "window": DENOISE_WINDOW}
    recipe = content_hash(recipe)
    return f"auto-{recipe}" + ("" if images == "none" else f"-{images}")


def export_lerobot(store, selection, encoder: FeatureEncoder, root: Path, *, repo_prefix: str = "local",
                   images: str = "none", actions: str = "executed") -> Path:  # fmt: skip
    """The LeRobot dataset of `selection` (a `selection.Selection`), built once and reused; `actions` is one of
    ACTION_LABELS."""
    if images not in IMAGE_MODES:
        raise ExportError(f"unknown image mode {images!r}; modes: {', '.join(IMAGE_MODES)}")
    if actions not in ACTION_LABELS:
        raise ExportError(f"unknown action labels {actions!r}; labels: {', '.join(ACTION_LABELS)}")
    if not selection.episode_ids:
        raise ExportError(
            f"selection {selection.selection_id} ({selection.rule}) holds no episodes: nothing to train on"
        )
    name = auto_dataset_name(selection.selection_id, images, actions)
    final = Path(root) / "lerobot" / name
    repo_id = f"{repo_prefix}/{name}"
    if reuse_or_clear(final):
        return final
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
        env_states = np.stack([
            encoder.environment_state(image, ep["instruction"], np.asarray(r["state"][:3]))
            for image, r in zip(rgb, rows, strict=True)
        ])  # fmt: skip
        executed = np.array([r["action"] for r in rows])
        labels = denoised_actions(executed) if actions == "denoised" else executed
        demos.append(Demo(ep["task"], ep["instruction"], ep["seed"] or 0, states, env_states, labels))
        frames.append(rgb if images != "none" else None)
    write_dataset(demos, final, repo_id, encoder.dim, frames=frames if images != "none" else None, mode=images)
    _check_readback(final, repo_id, len(demos))
    lineage = {
        "selection": selection.to_dict() | {"judged": None},
        "store": str(store.root),
        "encoder": encoder.to_dict(),
        "images": images,
        "actions": actions,
    }
    atomic_write_bytes(final / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())
    return final


def read_episodes(dataset: Path) -> list[Demo]:
    """The episodes of a LeRobot v3 dataset with this suite's features (state, environment_state, action)."""
    import pyarrow.parquet as pq

    dataset = Path(dataset)
    tasks = pq.read_table(dataset / "meta" / "tasks.parquet").to_pandas()
    instruction_of = {int(i): str(name) for name, i in zip(tasks.index, tasks["task_index"], strict=True)}
    columns = [OBS_STATE, OBS_ENV_STATE, ACTION, "episode_index", "task_index", "frame_index"]
    table = pq.read_table(sorted((dataset / "data").rglob("*.parquet")), columns=columns).to_pandas()
    table = table.sort_values(["episode_index", "frame_index"])
    episodes = []
    for _, frame in table.groupby("episode_index", sort=True):
        instruction = instruction_of[int(frame["task_index"].iloc[0])]
        arrays = [np.stack(frame[key].to_numpy()) for key in (OBS_STATE, OBS_ENV_STATE, ACTION)]
        episodes.append(Demo("", instruction, 0, *arrays))
    return episodes


def mix_with_pretraining(auto: Path, pretraining: Path, fraction: float, root: Path, *, seed: int = 0) -> Path:
    """D_auto plus whole pretraining episodes, drawn at random until they make up `fraction` of the frames
    (the rest is D_auto, all of it): `<root>/lerobot/mix-<id>`, built once and reused. Why whole episodes and
    a frame share: lerobot-train samples frames uniformly, so the frame share is the share of gradient steps."""
    if not 0 < fraction < 1:
        raise ExportError(f"finetune.mix_pretrain_fraction must be in (0, 1) to mix, got {fraction}")
    auto, pretraining = Path(auto).resolve(), Path(pretraining).resolve()
    for path in (auto, pretraining):
        if not (path / "meta" / "info.json").is_file():
            raise ExportError(f"{path} is not a finalized LeRobot dataset")
    mix_id = content_hash({"auto": auto.name, "pretraining": pretraining.name, "fraction": fraction, "seed": seed})
    final = Path(root) / "lerobot" / f"mix-{mix_id}"
    if reuse_or_clear(final):
        return final
    own, theirs = read_episodes(auto), read_episodes(pretraining)
    if own[0].env_states.shape[1] != theirs[0].env_states.shape[1]:
        raise ExportError(f"{auto.name} and {pretraining.name} encode the environment differently "
                          f"({own[0].env_states.shape[1]} vs {theirs[0].env_states.shape[1]} features)")  # fmt: skip
    want = fraction / (1 - fraction) * sum(len(e.actions) for e in own)
    picked, frames = [], 0
    for i in np.random.default_rng(seed).permutation(len(theirs)):
        if frames >= want:
            break
        picked.append(theirs[i])
        frames += len(theirs[i].actions)
    write_dataset(own + picked, final, f"local/{final.name}", own[0].env_states.shape[1])
    _check_readback(final, f"local/{final.name}", len(own) + len(picked))
    export = json.loads((auto / LINEAGE_FILE).read_text()) if (auto / LINEAGE_FILE).is_file() else {}
    lineage = export | {"mix": {"auto": str(auto), "pretraining": str(pretraining), "fraction": fraction,
                                "seed": seed, "auto_episodes": len(own), "pretraining_episodes": len(picked),
                                "pretraining_frames": frames, "exhausted": frames < want}}  # fmt: skip
    atomic_write_bytes(final / LINEAGE_FILE, json.dumps(lineage, indent=2).encode())
    return final
