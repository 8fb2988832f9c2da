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
- the evaluation conditions: "base" is the plain policy (one sample, executed), "steered" is Best-of-N with the
  config's verifier; both run on the fixed evaluation layouts.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, config_hash
from veritas_core.generators.pretrain import DEMO_SOURCES
from veritas_core.hashing import content_hash, source_hash
from veritas_core.staging import exclusive
from veritas_core.stats import rate_with_interval

PURPOSES = ("collect", "eval")


# The sources each step's result depends on: results computed by other code are not reused, while an edit to,
# say, the report leaves the rollouts (the expensive part) cached.
STEP_SOURCES = {
    "pretrain": (*DEMO_SOURCES, "generators"),
    # plus the planning package when the verifier reads a plan, and the verifier's own module (rollout_code):
    # an edit to one verifier re-runs its batches only
    # (the privileged potential, envs/tabletop/potential.py, only for batches that use it: see rollout_code)
    "rollouts": ("envs", "generators", "perception", "verifiers/base.py", "verifiers/baselines.py", "steering.py",
                 "batch.py", "rollout.py", "mcap_log.py", "images.py"),
    "select": ("selection.py",),
    "materialise": ("export.py", "lerobot_io.py", "generators/demos.py", "generators/features.py", "perception"),
    "finetune": ("finetune.py", "generators"),
    "learned": ("learned.py", "perception", "generators/features.py", "export.py", "lerobot_io.py",
                "verifiers/foresight.py"),
    "scaling": ("scaling.py", "export.py", "lerobot_io.py", "envs", "generators", "perception"),
    "report": ("report.py", "experiments.py", "stats.py", "flywheel.py", "planning/overlay.py", "audit.py",
               "taxonomy.py"),
}  # fmt: skip


def code_version(step: str | None = None) -> str:
    """Hash of the sources behind `step` (all of the library when None or not listed)."""
    return source_hash(*STEP_SOURCES[step]) if step in STEP_SOURCES else source_hash(".")


POTENTIAL = "envs/tabletop/potential.py"


def rollout_code(verifier: str, audit: bool = False) -> str:
    """The code version of a rollout batch steered by `verifier`: the rollout sources, the planning package if it
    reads a plan, the verifier's own module with the sources it declares (`VerifierBase.sources`), and the
    privileged potential when the verifier or the audit reads it."""
    import hashlib
    import inspect

    from veritas_core.hashing import PACKAGE_ROOT
    from veritas_core.verifiers.base import verifier_class

    cls = verifier_class(verifier)
    module = Path(inspect.getsourcefile(cls)).resolve()
    planning = ("planning",) if cls.needs_plan else ()
    potential = (POTENTIAL,) if cls.privileged or audit else ()
    if module.is_relative_to(PACKAGE_ROOT):
        own = (str(module.relative_to(PACKAGE_ROOT)),)
        return source_hash(*STEP_SOURCES["rollouts"], *planning, *potential, *own, *cls.sources, exclude=(POTENTIAL,))
    # a verifier registered from outside the library: its file's bytes version its batches
    outside = hashlib.sha256(module.read_bytes()).hexdigest()[:16]
    return source_hash(*STEP_SOURCES["rollouts"], *planning, *potential, *cls.sources, exclude=(POTENTIAL,)) + outside


def checkpoint_id(checkpoint: str | Path) -> str:
    """Content-addressed checkpoints live at .../<id>/pretrained_model; anything else is named by its path."""
    path = Path(checkpoint)
    return path.parent.name if path.name == "pretrained_model" else content_hash(str(path.resolve()))


def batch_specs(config: ExperimentConfig, task: str, purpose: str, round_k: int, repeat: int = 0):
    """The episodes of a batch. `repeat` k runs the same layouts with the k-th set of sampling seeds."""
    from veritas_core.rollout import collection_episodes, evaluation_episodes

    if purpose == "collect":  # new random layouts every round (round k starts at seed + 10,000 k)
        return collection_episodes(task, config.rollout.episodes_per_task, config.rollout.seed + 10_000 * round_k,
                                   repeat)  # fmt: skip
    if purpose == "eval":  # the same layouts and sampling seeds for every checkpoint: paired comparisons
        return evaluation_episodes(task, config.evaluate.episodes_per_task, config.evaluate.seed, repeat)
    raise ValueError(f"unknown purpose {purpose!r}; purposes: {', '.join(PURPOSES)}")


def parse_condition(condition: str) -> tuple[str, dict]:
    """`name[:k=v,...]` -> (verifier name, overrides). `n` and `h` set N and the execution horizon; other keys
    are verifier parameters. "base" and "steered" are the plain policy and the config's steering."""
    import yaml

    name, _, raw = condition.partition(":")
    try:
        overrides = {k.strip(): yaml.safe_load(v) for k, v in (p.split("=", 1) for p in raw.split(",") if p)}
    except ValueError:
        raise ValueError(f"condition {condition!r}: expected name[:key=value,...]") from None
    return name, overrides


def steer_settings(config: ExperimentConfig, checkpoint: str, condition: str, mcap_dir: str | None, meta: dict):
    """How a condition runs: "base" = the plain policy (one sample, no plan, executed as drawn; "base:h=H" at
    execution horizon H, the unsteered control of a horizon sweep); "steered" = the
    config's verifier, N and horizon; "NAME[:k=v,...]" = verifier NAME (its parameters from the config when it is
    the config's verifier, then k=v), with n=N and h=H overriding N and the horizon (e.g. "random:n=8",
    "veritas:n=16", "steered:h=2")."""
    from veritas_core.batch import SteerSettings

    settings = SteerSettings.from_config(config, checkpoint, mcap_dir, meta)
    name, overrides = parse_condition(condition)
    if name == "base":
        if set(overrides) - {"h"}:
            raise ValueError(f"condition {condition!r}: the plain policy takes only h=H")
        settings = replace(settings, n=1, verifier="first_sample", verifier_params={}, audit=False)
    if "audit" in overrides:
        settings = replace(settings, audit=bool(overrides.pop("audit")))
    if "planner" in overrides:  # e.g. "veritas:planner=oracle": the same verifier on the privileged expert trace
        kind = overrides.pop("planner")
        if kind not in ("offline", "openai", "oracle"):
            raise ValueError(f"condition {condition!r}: planner must be offline, openai or oracle, got {kind!r}")
        settings = replace(settings, planner={**settings.planner, "kind": kind})
    n, h = overrides.pop("n", settings.n), overrides.pop("h", settings.exec_horizon)
    if name not in ("steered", "base"):
        from veritas_core import verifiers  # noqa: F401 - registers the built-in verifiers
        from veritas_core.verifiers.base import VERIFIER_REGISTRY

        if name not in VERIFIER_REGISTRY:
            raise ValueError(f"condition {condition!r}: unknown verifier {name!r}; "
                             f"registered: {', '.join(sorted(VERIFIER_REGISTRY))}")  # fmt: skip
        base_params = settings.verifier_params if name == settings.verifier else {}
        settings = replace(settings, verifier=name, verifier_params={**base_params, **overrides})
    elif overrides:
        settings = replace(settings, verifier_params={**settings.verifier_params, **overrides})
    if not 1 <= int(h) <= config.generator.chunk_length:
        raise ValueError(f"condition {condition!r}: h must be in 1..{config.generator.chunk_length}")
    return replace(settings, n=int(n), exec_horizon=int(h))


def refuse_privileged_collection(config: ExperimentConfig, settings, purpose: str, condition: str) -> None:
    """A privileged reference (simulator state) never collects training data unless the config allows it."""
    if purpose == "collect" and settings.privileged and not config.flywheel.allow_privileged:
        raise ValueError(f"condition {condition!r} reads simulator state (verifier {settings.verifier!r}, planner "
                         f"{settings.planner.get('kind')!r}): a privileged reference never selects training data "
                         "unless flywheel.allow_privileged is true")  # fmt: skip


def rollout_key(config: ExperimentConfig, checkpoint: str, task: str, purpose: str, condition: str, round_k: int,
                repeat: int = 0):  # fmt: skip
    """The batch id: everything that decides which episodes a batch runs and how, and nothing else. An
    evaluation does not depend on the round that asks for it (a checkpoint evaluated as round k's result is round
    k+1's base, run once), nor on the condition's name ("steered" and "veritas" with the config's parameters are
    the same episodes)."""
    settings = steer_settings(config, checkpoint, condition, None, {})
    specs = [(s.label, s.sample_seed) for s in batch_specs(config, task, purpose, round_k, repeat)]
    collect_round = round_k if purpose == "collect" else None
    return content_hash({"checkpoint": checkpoint_id(checkpoint), "task": task, "purpose": purpose,
                         "round": collect_round, "n": settings.n, "h": settings.exec_horizon,
                         "verifier": settings.verifier, "params": settings.verifier_params,
                         "planner": settings.planner, "noise": settings.noise_scale, "image": settings.image_size,
                         "audit": settings.audit, "specs": specs,
                         "code": rollout_code(settings.verifier, settings.audit)})  # fmt: skip


def rollouts(config: ExperimentConfig, checkpoint: str, task: str, *, purpose: str, condition: str, round_k: int,
             root: Path, workers: int = 1, repeat: int = 0, on_progress=None) -> dict:  # fmt: skip
    """Run one batch into `<root>/store` (skipping its episodes already there); its summary. Every episode of
    every command runs here: `repeat` k samples the same layouts with the k-th seed set (see rollout.py)."""
    from veritas_core.batch import run_batch
    from veritas_core.store import EpisodeStore

    store = EpisodeStore(Path(root) / "store")
    batch_id = rollout_key(config, checkpoint, task, purpose, condition, round_k, repeat)
    split = "train" if purpose == "collect" else "eval"
    meta = {"config_hash": config_hash(config), "checkpoint_id": checkpoint_id(checkpoint), "round": round_k,
            "split": split, "batch_id": batch_id}  # fmt: skip
    settings = replace(steer_settings(config, str(checkpoint), condition, str(Path(root) / "mcap"), meta),
                       data_root=str(root))  # fmt: skip
    refuse_privileged_collection(config, settings, purpose, condition)
    specs = batch_specs(config, task, purpose, round_k, repeat)
    with exclusive(Path(root) / "locks" / f"{batch_id}.lock"):  # the same batch asked twice at once runs once
        done = {(r["label"], r["sample_seed"]) for r in batch_rows(store, [batch_id])}
        todo = [s for s in specs if (s.label, s.sample_seed) not in done]
        if todo:
            label = f"{purpose} {condition} {task}" + (f" (repeat {repeat})" if repeat else "")
            counted = (lambda what, n, total: on_progress(f"{label} {what}", n, total)) if on_progress else None
            run_batch(settings, todo, store, workers=workers, per_job=config.rollout.episodes_per_job,
                      on_progress=counted)  # fmt: skip
        rows = batch_rows(store, [batch_id])
    keys = [(r["label"], r["sample_seed"]) for r in rows]
    if len(keys) != len(set(keys)) or set(keys) != {(s.label, s.sample_seed) for s in specs}:
        raise RuntimeError(f"batch {batch_id}: the store holds {len(keys)} episodes for {len(specs)} specs")
    return {"batch_id": batch_id, "task": task, "purpose": purpose, "condition": condition, "round": round_k,
            "checkpoint": str(checkpoint), "store": str(store.root), "store_version": store.version(),
            "n": settings.n, "exec_horizon": settings.exec_horizon, "verifier": settings.verifier,
            "privileged": settings.privileged, "repeat": repeat,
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


def batch_rows(store, batch_ids: list[str], version: int | None = None) -> list[dict]:
    """Episode rows of the given batches (without frames)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not store.exists():
        return []
    table = store.episodes(version, frames=False)
    return table.filter(pc.is_in(table.column("batch_id"), value_set=pa.array(batch_ids, pa.string()))).to_pylist()


def select(store_root: str, store_version: int, batch_ids: list[str], rule: str, root: Path) -> dict:
    """Success filtering over the round's collection batches, pinned to a store version."""
    from veritas_core.selection import select_episodes
    from veritas_core.store import EpisodeStore

    selection = select_episodes(EpisodeStore(store_root), rule=rule, version=store_version, batches=batch_ids)
    path = Path(root) / "selections" / f"{selection.selection_id}.json"
    if not path.is_file():
        atomic_write_bytes(path, json.dumps(selection.to_dict() | {"store": store_root}, indent=2).encode())
    return {"selection_id": selection.selection_id, "path": str(path), "episodes": len(selection.episode_ids),
            "store_version": store_version, "rule": rule}  # fmt: skip


def load_selection(path: str | Path):
    from veritas_core.selection import Selection

    payload = json.loads(Path(path).read_text())
    return Selection(payload["selection_id"], payload["store_version"], payload["rule"], payload["filters"],
                     tuple(payload["episode_ids"]), payload.get("judged")), payload["store"]  # fmt: skip


def pretraining_dataset(config: ExperimentConfig, checkpoint: str | Path) -> Path:
    """The data to mix into a fine-tune: the configured dataset, else the demonstrations at the root of the
    checkpoint's lineage (the embedded base)."""
    from veritas_core.finetune import lineage_chain

    if config.finetune.mix_dataset is not None:
        return Path(config.finetune.mix_dataset)
    root = lineage_chain(Path(checkpoint))[-1]
    if root.get("kind") != "pretrain" or not root.get("dataset"):
        raise ValueError(f"{checkpoint} was not pretrained here: set finetune.mix_dataset to mix pretraining data")
    return Path(root["dataset"])


def materialise(config: ExperimentConfig, selection_path: str, checkpoint: str, root: Path) -> dict:
    """Selection -> D_auto as a LeRobot dataset (features from the checkpoint's encoder); mixed with pretraining
    episodes when finetune.mix_pretrain_fraction > 0. Returns the dataset to train on."""
    from veritas_core.export import export_lerobot, mix_with_pretraining
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.store import EpisodeStore

    selection, store_root = load_selection(selection_path)
    encoder = FeatureEncoder.load(checkpoint)
    labels = config.flywheel.action_labels
    auto = export_lerobot(EpisodeStore(store_root), selection, encoder, Path(root), actions=labels)
    result = {"auto": str(auto), "dataset": str(auto), "episodes": len(selection.episode_ids)}
    if config.flywheel.export_images != "none":
        images = export_lerobot(EpisodeStore(store_root), selection, encoder, Path(root),
                                images=config.flywheel.export_images, actions=labels)  # fmt: skip
        result["with_images"] = str(images)
    fraction = config.finetune.mix_pretrain_fraction
    if fraction > 0:
        mixed = mix_with_pretraining(auto, pretraining_dataset(config, checkpoint), fraction, Path(root),
                                     seed=config.seed)  # fmt: skip
        result["dataset"] = str(mixed)
    return result


def finetune(config: ExperimentConfig, checkpoint: str, dataset: str, root: Path, on_progress=None) -> dict:
    from veritas_core.finetune import finetune as run_finetune

    f = config.finetune
    model = run_finetune(Path(checkpoint), Path(dataset), Path(root), steps=f.steps, lr=f.lr,
                         batch_size=f.batch_size, seed=config.seed, config_hash=config_hash(config),
                         threads=config.runtime.torch_threads, on_progress=on_progress)  # fmt: skip
    return {"checkpoint": str(model), "parent": str(checkpoint), "dataset": str(dataset)}


def success_table(batches: list[dict]) -> dict[str, dict[str, dict]]:
    """condition label -> task -> rate with interval (plus "overall"), from batch summaries."""
    table: dict[str, dict[str, dict]] = {}
    for b in batches:
        table.setdefault(b["label"], {})[b["task"]] = {k: b[k] for k in ("successes", "trials", "rate",
                                                                          "ci95_low", "ci95_high")}  # fmt: skip
    for rows in table.values():
        wins, trials = sum(r["successes"] for r in rows.values()), sum(r["trials"] for r in rows.values())
        rows["overall"] = rate_with_interval(wins, trials)
    return table


def paired_differences(store_root: str, a: list[str], b: list[str]) -> dict[str, dict]:
    """Per task (and overall): success(b) - success(a) over episodes paired by layout and sampling seed."""
    from veritas_core.stats import paired_difference
    from veritas_core.store import EpisodeStore

    store = EpisodeStore(store_root)
    left = {(r["label"], r["sample_seed"]): r for r in batch_rows(store, a)}
    right = {(r["label"], r["sample_seed"]): r for r in batch_rows(store, b)}
    pairs: dict[str, list] = {}
    for key, row in left.items():
        if key in right:
            pairs.setdefault(row["task"], []).append((row["success"], right[key]["success"]))
    out = {task: paired_difference(p) for task, p in pairs.items()}
    if pairs:
        out["overall"] = paired_difference([p for ps in pairs.values() for p in ps])
    return out


def train_value_baseline(config: ExperimentConfig, checkpoint: str, store_root: str, store_version: int,
                         batch_ids: list[str], root: Path) -> dict:  # fmt: skip
    """The V-GPS-style Q-function, trained with IQL on the given (collection) batches' episodes and their
    success labels; features from the checkpoint's encoder."""
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.learned import IQLSettings, fit_from_store
    from veritas_core.store import EpisodeStore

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
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.learned import ScorerSettings, fit_scorer_from_dataset

    encoder = FeatureEncoder.load(checkpoint)
    if encoder is None:
        raise ValueError(f"{checkpoint} has no feature encoder: the RoboMonkey baseline needs the embedded features")
    dataset = pretraining_dataset(config, checkpoint)
    settings = ScorerSettings(steps=config.experiments.robomonkey_steps, seed=config.seed)
    return {"model": str(fit_scorer_from_dataset(dataset, encoder, Path(root), settings)), "dataset": str(dataset)}


def verifier_camera(config: ExperimentConfig):
    """The verifier camera of the config's suite (fixed across its tasks)."""
    from veritas_core.envs.registry import make_env

    env = make_env(config.sim.tasks[0], image_size=config.sim.image_size, render=False)
    try:
        return env.camera
    finally:
        env.close()


def train_learned_verifier(config: ExperimentConfig, name: str, store_root: str, store_version: int,
                           batch_ids: list[str], root: Path) -> dict:  # fmt: skip
    """A learned verifier (`learned = True`, e.g. foresight) trained on the given batches' episodes; its model
    file named relative to the data root, as conditions name it (`foresight:model=learned/...`)."""
    from veritas_core.store import EpisodeStore
    from veritas_core.verifiers.base import verifier_class

    cls = verifier_class(name)
    if not cls.learned:
        raise ValueError(f"verifier {name!r} is not trained on the episode store")
    store = EpisodeStore(store_root)
    rows = batch_rows(store, batch_ids, store_version)
    if not rows:
        raise ValueError(f"no episodes to train {name!r} on in batches {batch_ids}")
    path = cls.fit(store, [r["episode_id"] for r in rows], Path(root), camera=verifier_camera(config),
                   k=config.steer.exec_horizon, steps=config.experiments.foresight_steps, seed=config.seed)  # fmt: skip
    return {"model": str(Path(path).resolve().relative_to(Path(root).resolve())), "episodes": len(rows),
            "successes": sum(r["success"] for r in rows), "verifier": name}  # fmt: skip
