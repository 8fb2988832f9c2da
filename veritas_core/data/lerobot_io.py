"""LeRobot v3 datasets of this suite's episodes: the one writer (demonstrations, D_auto, mixes and expert subsets
all go through it) and the reader the mixes and learned verifiers use.

Features are the embedded policy's inputs: proprioception (`observation.state`), the encoder's
`observation.environment_state`, the 7-d action, the instruction as each frame's `task`; camera frames are
optional (`mode`: none, PNG images in the Parquet files, or one MP4 per episode). A dataset is written into a path
that does not exist yet, finalized (LeRobot's Parquet files have no footer until `finalize()`), then re-opened
with `LeRobotDataset` and its format checked, all before `staging.build_once` renames it into place.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from veritas_core.dataset_format import ACTION, ACTION_NAMES, FPS, OBS_ENV_STATE, OBS_STATE, STATE_NAMES, Demo
from veritas_core.images import decode_png

IMAGE_KEY = "observation.images.front"
# "none": the embedded policy's inputs only (smallest, what fine-tuning reads); "image": plus the camera frame per
# step as PNG inside the Parquet files; "video": plus the frames as one MP4 per episode (LeRobot's video mode),
# for policies that read images (SmolVLA, pi0, diffusion with a vision backbone) and for LeRobot's viewers.
IMAGE_MODES = ("none", "image", "video")
CODEBASE_VERSION = "v3.0"
ROBOT_TYPE = "veritas_tabletop_gripper"


class DatasetFormatError(RuntimeError):
    pass


def is_dataset(path: Path) -> bool:
    """A finalized LeRobot dataset (LeRobot writes meta/info.json at creation, so also look for the episodes
    table that only `finalize()` leaves complete)."""
    meta = Path(path) / "meta"
    return (meta / "info.json").is_file() and any((meta / "episodes").rglob("*.parquet"))


def dataset_features(
    env_state_dim: int | None, state_names: tuple[str, ...] = STATE_NAMES, action_names: tuple[str, ...] = ACTION_NAMES
) -> dict:
    """State, the project's environment state (left out when `env_state_dim` is None: a dataset for a policy
    that reads only camera and state) and action, with the components named (a policy trained elsewhere may read
    some of the state, and order either its own way: generator.features)."""
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (len(state_names),), "names": list(state_names)},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (env_state_dim,), "names": None},
        ACTION: {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)},
    }
    if env_state_dim is None:
        del features[OBS_ENV_STATE]
    return features


def write_dataset(target: Path, episodes: list[Demo], repo_id: str, env_state_dim: int | None, *,
                  frames: list[list[np.ndarray]] | None = None, mode: str = "none",
                  files: dict[str, bytes] | None = None,
                  image_keys: tuple[str, ...] = (IMAGE_KEY,), state_names: tuple[str, ...] = STATE_NAMES,
                  action_names: tuple[str, ...] = ACTION_NAMES) -> Path:  # fmt: skip
    """`episodes` (with their camera frames unless mode is none) as a finalized LeRobot v3 dataset at `target`,
    which must not exist; `files` ({relative path: bytes}) are written inside it too (lineage, labels). The frame
    goes under each of `image_keys` (the suite has one camera; a policy names it as it was trained to); without
    `env_state_dim` the dataset holds camera, state and action only."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if mode not in IMAGE_MODES:
        raise DatasetFormatError(f"unknown image mode {mode!r}; modes: {', '.join(IMAGE_MODES)}")
    if mode != "none" and frames is None:
        raise DatasetFormatError(f"image mode {mode!r} needs the camera frames")
    features = dataset_features(env_state_dim, state_names, action_names)
    if mode != "none":
        h, w, c = frames[0][0].shape
        for key in image_keys:
            features[key] = {"dtype": mode, "shape": (h, w, c), "names": ["height", "width", "channels"]}
    dataset = LeRobotDataset.create(repo_id, fps=FPS, features=features, root=Path(target), robot_type=ROBOT_TYPE,
                                    use_videos=mode == "video")  # fmt: skip
    for i, ep in enumerate(episodes):
        for t, (state, env_state, action) in enumerate(zip(ep.states, ep.env_states, ep.actions, strict=True)):
            frame = {OBS_STATE: state.astype(np.float32), ACTION: action.astype(np.float32), "task": ep.instruction}
            if env_state_dim is not None:
                frame[OBS_ENV_STATE] = env_state.astype(np.float32)
            if mode != "none":
                for key in image_keys:
                    frame[key] = frames[i][t]
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    for relative, payload in (files or {}).items():
        (Path(target) / relative).write_bytes(payload)
    check_readback(Path(target), repo_id, len(episodes))
    return Path(target)


def check_readback(path: Path, repo_id: str, episodes: int) -> None:
    """Re-open with LeRobot: a version drift or a short write is caught before the dataset is published."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=path)
    version, total = dataset.meta.info.codebase_version, dataset.meta.total_episodes
    if version != CODEBASE_VERSION or total != episodes:
        raise DatasetFormatError(f"{path.name} read back as LeRobot {version} with {total} episodes, expected "
                                 f"{CODEBASE_VERSION} with {episodes}")  # fmt: skip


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


def image_mode(dataset: Path) -> str:
    """How a dataset keeps the camera frame: none, image (PNG in the Parquet files) or video (MP4 files)."""
    feature = json.loads((Path(dataset) / "meta" / "info.json").read_text())["features"].get(IMAGE_KEY)
    return "none" if feature is None else feature["dtype"]


def read_frames(dataset: Path) -> list[list[np.ndarray]]:
    """The camera frames (H, W, 3 uint8) of every episode of a dataset this module wrote, in episode order: the PNG
    bytes in the Parquet files, or the MP4 files decoded front to back (each episode a span of one file's
    timestamps, LeRobot v3's layout) rather than seeked frame by frame."""
    import pyarrow.parquet as pq

    dataset = Path(dataset)
    mode = image_mode(dataset)
    if mode == "none":
        raise DatasetFormatError(f"{dataset.name} has no camera frames ({IMAGE_KEY})")
    if mode == "image":
        columns = [IMAGE_KEY, "episode_index", "frame_index"]
        table = pq.read_table(sorted((dataset / "data").rglob("*.parquet")), columns=columns).to_pandas()
        table = table.sort_values(["episode_index", "frame_index"])
        return [[decode_png(cell["bytes"]) for cell in group[IMAGE_KEY]]
                for _, group in table.groupby("episode_index", sort=True)]  # fmt: skip
    import av

    prefix = f"videos/{IMAGE_KEY}"
    episodes = pq.read_table(sorted((dataset / "meta" / "episodes").rglob("*.parquet"))).to_pandas()
    episodes = episodes.sort_values("episode_index")
    fps = json.loads((dataset / "meta" / "info.json").read_text())["fps"]
    decoded: dict[tuple[int, int], list[tuple[float, np.ndarray]]] = {}
    frames = []
    for _, ep in episodes.iterrows():
        key = (int(ep[f"{prefix}/chunk_index"]), int(ep[f"{prefix}/file_index"]))
        if key not in decoded:
            path = dataset / "videos" / IMAGE_KEY / f"chunk-{key[0]:03d}" / f"file-{key[1]:03d}.mp4"
            with av.open(str(path)) as container:
                decoded[key] = [(float(f.time), f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
        start, length = float(ep[f"{prefix}/from_timestamp"]), int(ep["length"])
        # frame t of the episode sits at start + t / fps; half a frame's slack absorbs the container's rounding
        mine = [image for time, image in decoded[key] if time >= start - 0.5 / fps][:length]
        if len(mine) != length:
            raise DatasetFormatError(f"{dataset.name}: episode {int(ep['episode_index'])} has {len(mine)} video "
                                     f"frames for length {length}")  # fmt: skip
        frames.append(mine)
    return frames
