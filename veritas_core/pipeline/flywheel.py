"""The flywheel's steps (the paper's Algorithm 1) as plain functions over content ids and paths.

Each step takes ids and paths, does its work idempotently and returns a small JSON-able dict; `tasks/` wraps each
as a cached Prefect task and `flows/` chains them. The id of each step's result is a content hash of its inputs,
so a step asked again for the same inputs finds its earlier result instead of redoing it:
- `rollouts`: one batch (one sim task, one condition) -> episodes in the store tagged with the batch id. Episodes
  of the batch already in the store (a run killed midway) are not run again, so a resumed round neither repeats
  nor duplicates episodes, and the batch returns exactly its own episodes.
- `select`: the batches' episodes at a pinned store version -> a selection (saved as JSON under its id).
- `materialise`: selection -> LeRobot dataset (D_auto), optionally mixed with pretraining episodes.
- `finetune`: (checkpoint, dataset) -> new checkpoint with its lineage.
The conditions a batch runs under ("base", "steered", "veritas:n=16", ...) are parsed in
veritas_core/steering/conditions.py; the code versions that key cached results are in versions.py.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from veritas_core.analysis.audit import audit_metrics, replay_scores
from veritas_core.analysis.stats import rate_with_interval
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, config_hash
from veritas_core.data.export import export_lerobot, export_record, mix_with_pretraining
from veritas_core.data.lerobot_io import IMAGE_KEY
from veritas_core.data.selection import load_selection, select_episodes
from veritas_core.data.store import EpisodeStore, batch_rows, labelled_ids
from veritas_core.dataset_format import OBS_ENV_STATE
from veritas_core.envs.registry import suite_camera
from veritas_core.generators.features import FeatureEncoder
from veritas_core.hashing import content_hash
from veritas_core.pipeline.versions import checkpoint_id, rollout_code
from veritas_core.planning.planners import make_planner
from veritas_core.staging import exclusive
from veritas_core.steering.batch import resolve_model_path, run_batch
from veritas_core.steering.conditions import batch_specs, refuse_privileged_collection, steer_settings
from veritas_core.training.finetune import finetune as run_finetune
from veritas_core.training.finetune import interpolate, pretraining_dataset, resolve_device
from veritas_core.verifiers import make_verifier
from veritas_core.verifiers.base import VerifierBase, verifier_class
from veritas_core.verifiers.learned import IQLSettings, ScorerSettings, fit_from_store, fit_scorer_from_dataset


def rollout_key(config: ExperimentConfig, checkpoint: str, task: str, purpose: str, condition: str, round_k: int,
                repeat: int = 0):  # fmt: skip
    """The batch id: everything that decides which episodes a batch runs and how, and nothing else. An
    evaluation does not depend on the round that asks for it (a checkpoint evaluated as round k's result is round
    k+1's base, run once), nor on the condition's name ("steered" and "veritas" with the config's parameters are
    the same episodes)."""
    settings = steer_settings(config, checkpoint, condition, None, {})
    frames = frames_of(config, purpose, settings.audit)
    specs = [(s.label, s.sample_seed) for s in batch_specs(config, task, purpose, round_k, repeat)]
    collect_round = round_k if purpose in ("collect", "validate") else None
    return content_hash({"checkpoint": checkpoint_id(checkpoint), "task": task, "purpose": purpose,
                         "round": collect_round, "n": settings.n, "h": settings.exec_horizon,
                         "verifier": settings.verifier, "params": settings.verifier_params,
                         "planner": settings.planner, "noise": settings.noise_scale, "image": settings.image_size,
                         "audit": settings.audit, "specs": specs,
                         "code": rollout_code(settings.verifier, settings.audit)}
                        | ({"features": settings.layout} if settings.layout else {})
                        | ({"frames": frames} if frames != "every_step" else {}))  # fmt: skip


def frames_of(config: ExperimentConfig, purpose: str, audit: bool) -> str:
    """Which frames a batch renders and stores: an evaluation's and a validation's (scored, never trained on) as
    evaluate.frames says; a collection's all of them (they are its dataset's and its learned verifier's), and an
    audited batch's (it is there to replay any verifier offline, one that tracks every frame too)."""
    return "every_step" if purpose == "collect" or audit else config.evaluate.frames


def batch_parts(config: ExperimentConfig, task: str, purpose: str, round_k: int, repeat: int = 0) -> int:
    """How many jobs of rollout.episodes_per_job episodes a batch splits into: the tasks a task runner that is
    the parallelism itself (Dask) fans a batch out to, so a cluster with more workers than sim tasks uses them."""
    specs = batch_specs(config, task, purpose, round_k, repeat)
    return max(1, -(-len(specs) // config.rollout.episodes_per_job))


def rollout_part(config: ExperimentConfig, checkpoint: str, task: str, *, purpose: str, condition: str,
                 round_k: int, root: Path, part: int, parts: int, repeat: int = 0,
                 on_progress=None) -> dict:  # fmt: skip
    """Job `part` of `parts` of a batch (its episodes part, part + parts, ...), run in this process into the store
    under the batch's id, skipping its episodes already there. The whole batch (`rollouts`) then finds every
    episode in the store and runs none: the same episodes as one process running the batch, whatever ran them."""
    if not 0 <= part < parts:
        raise ValueError(f"part {part} of {parts}: expected 0 <= part < parts")
    store = EpisodeStore(Path(root) / "store")
    batch_id, settings = _batch_settings(config, checkpoint, task, purpose, condition, round_k, root, repeat)
    specs = batch_specs(config, task, purpose, round_k, repeat)[part::parts]
    with exclusive(Path(root) / "locks" / f"{batch_id}.part{part}of{parts}.lock"):
        _, todo = _missing(store, batch_id, specs)
        if todo:
            counted = (lambda what, n, total: on_progress(f"{purpose} {condition} {task} part {part + 1}/{parts} "
                                                          f"{what}", n, total)) if on_progress else None  # fmt: skip
            run_batch(settings, todo, store, workers=0, per_job=len(todo), on_progress=counted)
    return {"batch_id": batch_id, "part": part, "parts": parts, "episodes": len(specs), "ran": len(todo)}


def _missing(store, batch_id: str, specs: list) -> tuple[set, list]:
    """(label, sample seed) of the batch's episodes already in the store, and the specs still to run."""
    done = {(r["label"], r["sample_seed"]) for r in batch_rows(store, [batch_id])}
    return done, [s for s in specs if (s.label, s.sample_seed) not in done]


def _batch_settings(config: ExperimentConfig, checkpoint: str, task: str, purpose: str, condition: str,
                    round_k: int, root: Path, repeat: int):  # fmt: skip
    """A batch's id and the settings its episodes run under (refused here if it would collect privileged)."""
    batch_id = rollout_key(config, checkpoint, task, purpose, condition, round_k, repeat)
    split = {"collect": "train", "validate": "val"}.get(purpose) or ("test" if config.evaluate.split == "test"
                                                                      else "eval")  # fmt: skip
    meta = {"config_hash": config_hash(config), "checkpoint_id": checkpoint_id(checkpoint), "round": round_k,
            "split": split, "batch_id": batch_id}  # fmt: skip
    settings = steer_settings(config, str(checkpoint), condition, str(Path(root) / "mcap"), meta)
    settings = replace(settings, data_root=str(root), frames=frames_of(config, purpose, settings.audit))
    refuse_privileged_collection(config, settings, purpose, condition)
    return batch_id, settings


def rollouts(config: ExperimentConfig, checkpoint: str, task: str, *, purpose: str, condition: str, round_k: int,
             root: Path, workers: int = 1, repeat: int = 0, on_progress=None) -> dict:  # fmt: skip
    """Run one batch into `<root>/store` (skipping its episodes already there); its summary. Every episode of
    every command runs here: `repeat` k samples the same layouts with the k-th seed set (see rollout.py)."""
    store = EpisodeStore(Path(root) / "store")
    batch_id, settings = _batch_settings(config, checkpoint, task, purpose, condition, round_k, root, repeat)
    specs = batch_specs(config, task, purpose, round_k, repeat)
    with exclusive(Path(root) / "locks" / f"{batch_id}.lock"):  # the same batch asked twice at once runs once
        done, todo = _missing(store, batch_id, specs)
        if todo:
            label = f"{purpose} {condition} {task}" + (f" (repeat {repeat})" if repeat else "")
            counted = (lambda what, n, total: on_progress(f"{label} {what}", n, total)) if on_progress else None
            # every batch of this process shares one pool of rollout.workers processes, started once (see
            # steering.batch.shared_pool): the same number of processes at a time as one pool per batch
            run_batch(settings, todo, store, workers=max(workers, config.rollout.workers) if workers else 0,
                      per_job=config.rollout.episodes_per_job, on_progress=counted, shared=workers > 0)  # fmt: skip
        rows = batch_rows(store, [batch_id])
    keys = [(r["label"], r["sample_seed"]) for r in rows]
    if len(keys) != len(set(keys)) or set(keys) != {(s.label, s.sample_seed) for s in specs}:
        raise RuntimeError(f"batch {batch_id}: the store holds {len(keys)} episodes for {len(specs)} specs")
    return {"batch_id": batch_id, "task": task, "purpose": purpose, "condition": condition, "round": round_k,
            "checkpoint": str(checkpoint), "store": str(store.root), "store_version": store.version(),
            "n": settings.n, "exec_horizon": settings.exec_horizon, "verifier": settings.verifier,
            "privileged": settings.privileged, "repeat": repeat,
            "sim_labels": verifier_class(settings.verifier).sim_labels,
            "resumed": len(done), "ran": len(todo),
            # episodes whose plan failed (a rejected reply, an endpoint down): they ran unsteered, counted apart
            "plan_errors": sum(1 for r in rows if r.get("plan_error")),
            **rate_with_interval(sum(r["success"] for r in rows), len(rows))}  # fmt: skip


def rollout_report(config: ExperimentConfig, checkpoint: str, *, purpose: str, condition: str, root: Path,
                   round_k: int = 0, workers: int = 1, repeat: int = 0, on_progress=None) -> dict:  # fmt: skip
    """One batch per sim task (`rollouts`), and success per task and overall with 95% intervals: what
    `veritas rollout`, `eval` and `spread` print."""
    batches = [rollouts(config, checkpoint, task, purpose=purpose, condition=condition, round_k=round_k, root=root,
                        workers=workers, repeat=repeat, on_progress=on_progress)
               for task in config.sim.tasks]  # fmt: skip
    first = batches[0]
    return {"store": first["store"], "store_version": max(b["store_version"] for b in batches),
            "condition": condition, "verifier": first["verifier"], "n": first["n"],
            "exec_horizon": first["exec_horizon"], "checkpoint": str(checkpoint), "purpose": purpose,
            "round": round_k, "repeat": repeat, "batches": {b["task"]: b["batch_id"] for b in batches},
            "ran": sum(b["ran"] for b in batches), "resumed": sum(b["resumed"] for b in batches),
            "tasks": {b["task"]: {k: b[k] for k in ("successes", "trials", "rate", "ci95_low", "ci95_high")}
                      for b in batches},
            "overall": rate_with_interval(sum(b["successes"] for b in batches),
                                          sum(b["trials"] for b in batches))}  # fmt: skip


def select(store_root: str, store_version: int, batch_ids: list[str], rule: str, root: Path) -> dict:
    """Success filtering over the round's collection batches, pinned to a store version."""
    selection = select_episodes(EpisodeStore(store_root), rule=rule, version=store_version, batches=batch_ids)
    path = Path(root) / "selections" / f"{selection.selection_id}.json"
    if not path.is_file():
        atomic_write_bytes(path, json.dumps(selection.to_dict() | {"store": store_root}, indent=2).encode())
    return {"selection_id": selection.selection_id, "path": str(path), "episodes": len(selection.episode_ids),
            "store_version": store_version, "rule": rule}  # fmt: skip


def checkpoint_inputs(checkpoint: str | Path) -> dict:
    """A LeRobot checkpoint's input features (its config.json's), read without loading it."""
    return json.loads((Path(checkpoint) / "config.json").read_text()).get("input_features") or {}


def checkpoint_cameras(checkpoint: str | Path, inputs: dict | None = None) -> list[str]:
    """The camera inputs a LeRobot checkpoint reads (its VISUAL input features)."""
    inputs = checkpoint_inputs(checkpoint) if inputs is None else inputs
    return sorted(k for k, f in inputs.items() if (f or {}).get("type") == "VISUAL")


def validation_verdict(parent: list[dict], tuned: list[dict]) -> dict:
    """Whether a round keeps its fine-tune: its unsteered successes on the round's validation layouts (the same
    layouts and seeds as its parent's, `parent`/`tuned` their batches) at least its parent's. Ties keep the fine-tune:
    it holds the round's new data, and the lineage moves on with it."""
    p, t = (sum(b["successes"] for b in batches) for batches in (parent, tuned))
    trials = sum(b["trials"] for b in parent)
    return {
        "parent": p,
        "fine_tuned": t,
        "trials": trials,
        "keep": t >= p,
        "batches": {"parent": [b["batch_id"] for b in parent], "fine_tuned": [b["batch_id"] for b in tuned]},
    }


def materialise(config: ExperimentConfig, selection_path: str, checkpoint: str, root: Path) -> dict:
    """Selection -> D_auto as a LeRobot dataset (features from the checkpoint's encoder); mixed with pretraining
    episodes when finetune.mix_pretrain_fraction > 0. Returns the dataset to train on: for a policy that reads the
    camera (ACT, diffusion with images, a VLA), the export with its frames as video."""
    from veritas_core.generators.lerobot_adapter import find_encoder  # lazy: it imports torch (import cost)

    selection, store_root = load_selection(selection_path)
    encoder, looked = find_encoder(Path(checkpoint))
    inputs = checkpoint_inputs(checkpoint)
    cameras = checkpoint_cameras(checkpoint, inputs)
    labels = config.flywheel.action_labels
    store = EpisodeStore(store_root)
    if encoder is None:
        # A policy trained elsewhere on a camera and proprioception (ACT, diffusion, a VLA): D_auto holds what it
        # reads, camera, state and action, its frame under each camera key it was trained with (the suite has one
        # camera, which the generator adapter gives it under those keys too), and no encoder is needed.
        if OBS_ENV_STATE in inputs or not cameras:
            need = (
                f"it reads {OBS_ENV_STATE}, which only a veritas_encoder.json computes"
                if OBS_ENV_STATE in inputs
                else "it reads no camera, and without one the state alone says nothing of the scene"
            )
            raise ValueError(f"{checkpoint}: no veritas_encoder.json to compute D_auto's features and {need} (looked "
                             f"at: {'; '.join(looked)})")  # fmt: skip
        images = "video" if config.flywheel.export_images == "none" else config.flywheel.export_images
        auto = export_lerobot(store, selection, None, Path(root), images=images, actions=labels,
                              image_keys=tuple(cameras), layout=config.generator.features.layout())  # fmt: skip
        result = {"auto": str(auto), "dataset": str(auto), "with_images": str(auto),
                  "episodes": len(selection.episode_ids)}  # fmt: skip
        if config.finetune.mix_pretrain_fraction > 0:
            pretraining_dataset(config, checkpoint)  # refused, naming finetune.mix_dataset
        return result
    unknown = [c for c in cameras if c != IMAGE_KEY]
    if unknown:
        raise ValueError(f"{checkpoint} reads cameras this suite does not record ({', '.join(unknown)}); the store "
                         f"keeps {IMAGE_KEY}")  # fmt: skip
    auto = export_lerobot(store, selection, encoder, Path(root), actions=labels)
    result = {"auto": str(auto), "dataset": str(auto), "episodes": len(selection.episode_ids)}
    images = "video" if cameras and config.flywheel.export_images == "none" else config.flywheel.export_images
    if images != "none":
        result["with_images"] = str(export_lerobot(store, selection, encoder, Path(root), images=images,
                                                   actions=labels))  # fmt: skip
    if cameras:
        result["dataset"] = result["with_images"]
    fraction = config.finetune.mix_pretrain_fraction
    if fraction > 0:
        # a camera policy's mix is built on the export with its frames, so that every mixed frame has one
        mixed = mix_with_pretraining(Path(result["dataset"]), pretraining_dataset(config, checkpoint), fraction,
                                     Path(root), seed=config.seed)  # fmt: skip
        result["dataset"] = str(mixed)
    return result


def finetune_steps(config: ExperimentConfig, dataset: str | Path) -> int:
    """finetune.steps, or steps_per_episode x the verified successes D_auto holds where that is more."""
    f = config.finetune
    if not f.steps_per_episode:
        return f.steps
    return max(f.steps, math.ceil(f.steps_per_episode * auto_episodes(Path(dataset))))


def auto_episodes(dataset: Path) -> int:
    """The verified successes a dataset was exported from (its selection, before any pretraining mix); a mix of
    trajectories from elsewhere (the expert subsets of `data-scaling`): those, not the replayed pretraining
    episodes; a dataset exported elsewhere: its episodes."""
    record = export_record(dataset)
    selection = record.get("selection") or {}
    if "episode_ids" in selection:
        return len(selection["episode_ids"])
    if "auto_episodes" in (record.get("mix") or {}):
        return int(record["mix"]["auto_episodes"])
    return int(json.loads((dataset / "meta" / "info.json").read_text())["total_episodes"])


def finetune(config: ExperimentConfig, checkpoint: str, dataset: str, root: Path, on_progress=None) -> dict:
    f = config.finetune
    model = run_finetune(Path(checkpoint), Path(dataset), Path(root), steps=finetune_steps(config, dataset), lr=f.lr,
                         batch_size=f.batch_size, seed=config.seed, config_hash=config_hash(config),
                         threads=config.runtime.torch_threads, device=resolve_device(f.device),
                         ema_decay=f.ema_decay, on_progress=on_progress)  # fmt: skip
    if f.interpolate < 1:  # pulled back toward its parent in weight space (WiSE-FT)
        model = interpolate(Path(checkpoint), model, f.interpolate, Path(root))
    return {"checkpoint": str(model), "parent": str(checkpoint), "dataset": str(dataset)}


def train_value_baseline(config: ExperimentConfig, checkpoint: str, store_root: str, store_version: int,
                         batch_ids: list[str], root: Path) -> dict:  # fmt: skip
    """The V-GPS-style Q-function, trained with IQL on the given (collection) batches' episodes and their
    success labels; features from the checkpoint's encoder."""
    store = EpisodeStore(store_root)
    rows = batch_rows(store, batch_ids, store_version)
    encoder = FeatureEncoder.load(checkpoint)
    if encoder is None:
        raise ValueError(f"{checkpoint} has no feature encoder: the V-GPS baseline needs the embedded features")
    settings = IQLSettings(steps=config.experiments.vgps_steps, seed=config.seed)
    path = fit_from_store(store, [r["episode_id"] for r in rows], encoder, Path(root), settings, store_version)
    return {"model": str(path), "episodes": len(rows), "successes": sum(r["success"] for r in rows)}


def train_action_scorer(config: ExperimentConfig, checkpoint: str, root: Path) -> dict:
    """The RoboMonkey-style action scorer, trained on the pretraining demonstrations (their states with
    perturbed actions ranked by distance to the demonstrated action)."""
    encoder = FeatureEncoder.load(checkpoint)
    if encoder is None:
        raise ValueError(f"{checkpoint} has no feature encoder: the RoboMonkey baseline needs the embedded features")
    dataset = pretraining_dataset(config, checkpoint)
    settings = ScorerSettings(steps=config.experiments.robomonkey_steps, seed=config.seed)
    return {"model": str(fit_scorer_from_dataset(dataset, encoder, Path(root), settings)), "dataset": str(dataset)}


def verifier_camera(config: ExperimentConfig):
    """The verifier camera of the config's suite (fixed across its tasks)."""
    return suite_camera(config.sim.tasks[0], config.sim.image_size)


def train_learned_verifier(config: ExperimentConfig, name: str, store_root: str, store_version: int,
                           batch_ids: list[str], root: Path, options: dict | None = None) -> dict:  # fmt: skip
    """A learned verifier (`learned = True`, e.g. foresight) trained on the given batches' episodes; its model
    file named relative to the data root, as conditions name it (`foresight:model=learned/...`). `options` go to
    its `fit` (the counterfactual student's `inputs`)."""
    cls = verifier_class(name)
    if not cls.learned:
        raise ValueError(f"verifier {name!r} is not trained on the episode store")
    store = EpisodeStore(store_root)
    rows = batch_rows(store, batch_ids, store_version)
    if not rows:
        raise ValueError(f"no episodes to train {name!r} on in batches {batch_ids}")
    path = cls.fit(store, [r["episode_id"] for r in rows], Path(root), camera=verifier_camera(config),
                   k=config.steer.exec_horizon, steps=config.experiments.foresight_steps, seed=config.seed,
                   **(options or {}))  # fmt: skip
    return {"model": str(Path(path).resolve().relative_to(Path(root).resolve())), "episodes": len(rows),
            "successes": sum(r["success"] for r in rows), "verifier": name, **(options or {})}  # fmt: skip


def replay_audit(config: ExperimentConfig, store_root: str, store_version: int, batch_ids: list[str], verifier: str,
                 params: dict, root: Path) -> dict:  # fmt: skip
    """A verifier replayed offline on the logged candidates of audited batches (the same decisions for every
    verifier asked): its rank agreement with the lookahead (veritas_core.analysis.audit.audit_metrics, overall),
    which is how input ablations and the two learned routes are compared on equal decisions."""
    store = EpisodeStore(store_root)
    rows = batch_rows(store, batch_ids, store_version)
    camera = verifier_camera(config)
    resolved = resolve_model_path(params, Path(root))
    planner = make_planner(config.planner, cache_dir=Path(root) / "vlm_cache") if verifier_class(verifier).needs_plan \
        else None  # fmt: skip
    replayed = replay_scores(store, [r["episode_id"] for r in rows], lambda: make_verifier(verifier, **resolved),
                             lambda task: camera, planner, store_version)  # fmt: skip
    return {"verifier": verifier, "params": params, **audit_metrics(replayed)}


def collection_audit(store_root: str, store_version: int, batch_ids: list[str]) -> dict:
    """How well the verifier that collected ranked its own candidates: its logged scores against the privileged
    lookahead's potentials of the same candidates, on the audited decisions of the collection batches (decisions
    it was not trained on: a learned verifier is trained before the round collects)."""
    store = EpisodeStore(store_root)
    ids = [r["episode_id"] for r in batch_rows(store, batch_ids, store_version)]
    steps = store.steps(ids, store_version, columns=["decision", "chosen", "scores", "oracle"]).to_pylist()
    metrics = audit_metrics(steps)
    kept = ("decisions", "kendall_tau", "kendall_tau_ci95", "argmax_agreement", "regret", "selection_efficiency")
    return {k: metrics[k] for k in kept}


def audit_by_replay(config: ExperimentConfig, store_root: str, store_version: int, batch_ids: list[str],
                    workers: int = 0, on_progress=None) -> dict:  # fmt: skip
    """Label the batches' unaudited episodes with the lookahead's potentials by deterministic replay
    (steering/replay_audit.py): what a round collected unaudited, audited when a later round first reads it.
    `audit_id` names the labels (None when every episode was audited at collection, so that reading them keys
    nothing new)."""
    from veritas_core.steering.replay_audit import replay_audit

    store = EpisodeStore(store_root)
    rows = batch_rows(store, batch_ids, store_version)
    replayed = replay_audit(store, rows, store_version, image_size=config.sim.image_size, workers=workers,
                            on_progress=on_progress)  # fmt: skip
    by_replay = store.audited_ids({r["episode_id"] for r in rows})  # now or by an earlier replay
    audit_id = content_hash({"batches": sorted(batch_ids), "version": store_version, "method": "replay"}) \
        if by_replay else None  # fmt: skip
    return replayed | {"audit_id": audit_id, "audited_at_collection": len(rows) - len(by_replay)}


def audit_last_round(config: ExperimentConfig, line, workers: int = 0, on_progress=None) -> dict:
    """The last finished round's collection audited now, by the replay the next round would run (its labels go to
    the store's audits table, so that round finds them there and replays nothing), and its collecting verifier's
    ranking quality recorded on the round's manifest entry, where the lineage's rows read it. Without it a
    lineage's last round shows no tau until a round after it runs. The audit already recorded, if any, is returned
    as it is. Raises ValueError for a lineage with no rounds, or a verifier that learns no simulator labels (its
    collection is never audited), and LineageBusy while a run holds the lineage."""
    rounds = line.rounds()
    if not rounds:
        raise ValueError(f"lineage {line.name} has no finished round to audit")
    entry = rounds[-1]
    summary = json.loads(Path(entry["summary"]).read_text())
    k = entry["round"]
    recorded = summary.get("collection_audit") or entry.get("collection_audit")
    if recorded:
        return {"round": k} | recorded
    if not verifier_class(summary["verifier"]).sim_labels:
        raise ValueError(f"lineage {line.name}: round {k} collected with {summary['verifier']!r}, which learns no "
                         "simulator labels; its collection is not audited")  # fmt: skip
    store_root = str(line.root / "store")
    with line.hold(k, wait=False, doing=f"auditing round {k}'s collection"):
        for batch in summary["collect"]:
            audit_by_replay(config, store_root, batch["store_version"], [batch["batch_id"]], workers, on_progress)
        version = max(b["store_version"] for b in summary["collect"])
        metrics = {"round": k, "method": "replay, on request"} | collection_audit(
            store_root, version, sorted(b["batch_id"] for b in summary["collect"])
        )
        line.annotate(k, "collection_audit", metrics)
    return metrics


def learned_from_store(config: ExperimentConfig, checkpoint: str | Path, root: Path) -> dict | None:
    """A model of the config's learned verifier trained on the labels the store already holds for `checkpoint`:
    its collection episodes (the audited ones, for a verifier that learns from simulator labels). What `veritas
    eval` and `rollout` fall back on when no lineage steered the checkpoint with one; None when the store holds no
    such episodes or the verifier is not trained on the store. The model is named by its episodes, so asking again
    reuses it."""
    cls = verifier_class(config.verifier.name)
    if not cls.learned or cls.fit.__func__ is VerifierBase.fit.__func__:  # not trained on the store (vgps)
        return None
    store = EpisodeStore(Path(root) / "store")
    if not store.exists():
        return None
    wanted = checkpoint_id(checkpoint)
    rows = [
        r
        for r in store.episodes(frames=False).to_pylist()
        if r["split"] == "train" and r["checkpoint_id"] == wanted and r["batch_id"]
    ]
    if cls.sim_labels:  # labelled at collection or by replay since
        audited = labelled_ids(store, rows)
        rows = [r for r in rows if r["episode_id"] in audited]
    if not rows:
        return None
    batches = sorted({r["batch_id"] for r in rows})
    model = train_learned_verifier(config, config.verifier.name, str(store.root), store.version(), batches, root)
    return model | {"batches": batches}
