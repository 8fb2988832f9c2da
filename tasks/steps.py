"""The flywheel's steps as Prefect tasks, each one `veritas_core.pipeline.flywheel` call.

Caching: a task's key is a content hash of its inputs (the config without its `runtime` section, checkpoint ids
and paths, which are content-addressed folders, store versions, selection ids) and of the library's code version,
so a second run of the same flywheel finds every result and shows every task `Cached`, while a change to the
config or the code recomputes. Results are persisted under `<data root>/prefect-results` (with_results below) so
the cache holds across processes. The library steps are idempotent on their own as well (a dataset or checkpoint
built before is found by its id), so a lost Prefect database costs minutes, not results.

A cache hit hands on paths, and Prefect caches the path, not the folder: so before a hit is used, `verified`
checks the outputs the cached result names (the folder is there and passes the quick half of `veritas reliability
check-root`: finalized LeRobot meta and Parquet footers; a checkpoint's config and safetensors header). A missing
or damaged output makes that one step run again, which rebuilds it under the same content-addressed name; every
other step stays Cached, and the next run finds the old record valid again.
"""

from __future__ import annotations

import contextlib
import threading
from datetime import timedelta
from pathlib import Path

from prefect import get_run_logger, task

from veritas_core.analysis.comparison import summarise_conditions
from veritas_core.analysis.report import write_experiment_report, write_round_report
from veritas_core.config import ExperimentConfig, config_key_record
from veritas_core.data.root_check import checkpoint_problem, dataset_problem
from veritas_core.generators import resolve_checkpoint
from veritas_core.hashing import content_hash
from veritas_core.pipeline import flywheel, versions
from veritas_core.progress import Milestones
from veritas_core.steering import conditions
from veritas_core.steering.condition import Condition
from veritas_core.training.scaling import auto_subsets, expert_subsets

# Parameters that say how to run a step, not what it computes: never part of a cache key.
HOW_NOT_WHAT = ("workers",)
# Parameters added to a task after its results were first keyed: left out of the key while None (their default),
# so a call that does not use one keeps the key it always had and its cached result.
ADDED_LATER = ("audits",)
# Task name -> the library step whose version keys its results (veritas_core.pipeline.versions.code_version).
TASK_STEP = {"experiment-report": "report", "audit-collection": "learned", "audit-by-replay": "learned",
             "train-vgps": "learned", "train-robomonkey": "learned", "train-verifier": "learned",
             "replay-audit": "learned", "auto-subsets": "scaling", "expert-subsets": "scaling"}  # fmt: skip


def content_key(context, parameters: dict) -> str:
    inputs = {k: v for k, v in parameters.items()
              if k not in HOW_NOT_WHAT and not (k in ADDED_LATER and v is None)}  # fmt: skip
    if isinstance(inputs.get("config"), dict):
        inputs["config"] = config_key_record({k: v for k, v in inputs["config"].items() if k != "runtime"})
    step = TASK_STEP.get(context.task.name, context.task.name)
    return f"{context.task.name}-{content_hash({'inputs': inputs, 'code': versions.code_version(step)})}"


def _outputs(task: str, result, root: Path) -> list[tuple[str, Path]]:
    """(kind, path) of the folders and files a step's cached result names, kind "dataset", "checkpoint" or
    "file". Only what the step itself built: its inputs (a parent checkpoint, the store) are other steps'."""
    if task == "pretrain":
        return [("checkpoint", Path(result))]
    if task == "finetune":
        return [("checkpoint", Path(result["checkpoint"]))]
    if task == "materialise":
        return [("dataset", Path(result[k])) for k in ("auto", "dataset", "with_images") if result.get(k)]
    if task in ("auto-subsets", "expert-subsets"):
        return [("dataset", Path(v[k])) for v in result.values() for k in ("dataset", "expert") if v.get(k)]
    if task == "select":
        return [("file", Path(result["path"]))]
    if task in ("train-verifier", "train-vgps", "train-robomonkey"):
        model = Path(result["model"])
        return [("file", model if model.is_absolute() else Path(root) / model)]
    if task in ("report", "experiment-report"):
        return [("file", Path(result["report"]))]
    return []


def output_problem(task: str, result, root: Path) -> str | None:
    """What is wrong with the outputs a cached result of `task` names, or None (see the module docstring)."""
    for kind, path in _outputs(task, result, root):
        if kind == "dataset":
            problem = dataset_problem(path)
        elif kind == "checkpoint":
            problem = checkpoint_problem(path)
        else:
            problem = None if path.is_file() and path.stat().st_size > 0 else f"{path} is missing or empty"
        if problem:
            return problem
    return None


def verified(key_fn):
    """`key_fn`, but a cached result whose outputs are gone or damaged is not used: the key is withheld (None), so
    Prefect runs the step, which rebuilds the output at the same content-addressed path."""

    def key(context, parameters: dict) -> str | None:
        base = key_fn(context, parameters)
        store = context.result_store
        try:
            if base is None or not store.exists(base):
                return base
            result = store.read(base).result
        except Exception:  # an unreadable record is Prefect's to handle: it recomputes
            return base
        try:
            problem = output_problem(context.task.name, result, data_root_of(parameters["config"]))
        except (KeyError, TypeError, AttributeError):  # a result of another shape: nothing this check knows
            return base
        if problem is None:
            return base
        with contextlib.suppress(Exception):  # the warning is for the log; never let it stop the rebuild
            get_run_logger().warning(f"the cached result's output is not usable ({problem}): building it again")
        return None

    return key


CACHED = {"cache_key_fn": verified(content_key), "persist_result": True,
          "cache_expiration": timedelta(days=365)}  # fmt: skip


def results_dir(root: Path) -> Path:
    return Path(root) / "prefect-results"


def with_results(prefect_task, root: Path):
    """The task writing its persisted results under this project's data root (a Path: a str is a block name)."""
    return prefect_task.with_options(result_storage=results_dir(root))


_SLOTS: dict[int, threading.BoundedSemaphore] = {}
_SLOTS_LOCK = threading.Lock()


def _process_slots(count: int) -> threading.BoundedSemaphore:
    with _SLOTS_LOCK:
        return _SLOTS.setdefault(count, threading.BoundedSemaphore(count))


def _config(config: dict) -> ExperimentConfig:
    return ExperimentConfig.model_validate(config)


def say(message: str) -> None:
    """One line in the task's Prefect log saying what the step did (the UI shows it beside the state)."""
    get_run_logger().info(message)


def progress_log() -> Milestones:
    """Long steps (demonstrations, lerobot-train, rollout batches) say how far they are, with counts and time left,
    one log line per tenth: the UI and the terminal are never silent for minutes."""
    return Milestones(say)


def data_root_of(config: dict) -> Path:
    return _config(config).data_root


@task(name="pretrain", **CACHED)
def pretrain_task(config: dict) -> str:
    """The base checkpoint: the configured LeRobot checkpoint, or the embedded policy (trained once, by id)."""
    experiment = _config(config)
    checkpoint = str(resolve_checkpoint(experiment, workers=experiment.rollout.workers, on_progress=progress_log()))
    say(f"base checkpoint {versions.checkpoint_id(checkpoint)} ({checkpoint})")
    return checkpoint


def rollout_run_name() -> str:
    """e.g. `eval-steered~3f2a-stack_cube-r1@ft-1a2b3c`: which batch, of which round and checkpoint, in the UI."""
    from prefect.runtime import task_run

    return short_rollout_name(task_run.parameters)


def short_rollout_name(p: dict) -> str:
    """A rollout task's name, at most 60 characters: purpose, the condition's verifier (its options as a 4-digit
    hash, so two conditions of one verifier differ), task, round and a short checkpoint tag. The full condition is
    in the run's parameters and its log; a 100-character name is cut in the UI's run list."""
    parsed = Condition.parse(p["condition"])
    options = str(parsed).partition(":")[2]  # the canonical text of its options: the same hash as before
    condition = parsed.name + (f"~{content_hash(options, 4)}" if options else "")
    tag = versions.checkpoint_id(p["checkpoint"]).replace("pretrain-", "pt-")
    tag = tag[: tag.index("-") + 7] if "-" in tag else tag[:10]
    return f"{p['purpose']}-{condition}-{p['task']}-r{p['round_k']}@{tag}"[:60]


def batch_key(context, parameters: dict) -> str:
    """A rollout task is cached on its batch id (pipeline/flywheel.py rollout_key): everything that decides its
    episodes, including the code of the verifier that steers them and nothing else."""
    p = parameters
    config = _config(p["config"])
    settings = conditions.steer_settings(config, p["checkpoint"], p["condition"], None, {})
    conditions.refuse_privileged_collection(config, settings, p["purpose"], p["condition"])  # before any cache hit
    return "rollouts-" + flywheel.rollout_key(config, p["checkpoint"], p["task"], p["purpose"], p["condition"],
                                              p["round_k"])  # fmt: skip


@task(name="rollouts", task_run_name=rollout_run_name, **{**CACHED, "cache_key_fn": batch_key})
def rollouts_task(config: dict, checkpoint: str, task: str, purpose: str, condition: str, round_k: int,
                  workers: int = 1) -> dict:  # fmt: skip
    """One batch of episodes (one sim task, one condition) into the store: its summary and batch id. At most
    rollout.workers batches spawn processes at once in this process, whatever task runner submitted them (a flow
    called without the config's runner would otherwise start one process per batch)."""
    experiment = _config(config)
    with _process_slots(max(experiment.rollout.workers, 1)) if workers else contextlib.nullcontext():
        batch = flywheel.rollouts(experiment, checkpoint, task, purpose=purpose, condition=condition,
                                  round_k=round_k, root=data_root_of(config), workers=workers,
                                  on_progress=progress_log())  # fmt: skip
    say(
        f"{purpose} {condition} on {task} with {versions.checkpoint_id(checkpoint)}: {batch['successes']}/"
        f"{batch['trials']} successes [{batch['ci95_low']:.2f}, {batch['ci95_high']:.2f}], {batch['ran']} episodes "
        f"run, {batch['resumed']} already in the store; batch {batch['batch_id']}, store v{batch['store_version']}"
        + (f"; {batch['plan_errors']} without a plan (ran unsteered: see plan_error)" if batch["plan_errors"] else "")
    )
    return batch


def part_key(context, parameters: dict) -> str:
    """A batch's job is cached on the batch id and which part of it it is."""
    p = parameters
    return f"{batch_key(context, p)}-part{p['part']}of{p['parts']}"


def part_run_name() -> str:
    from prefect.runtime import task_run

    p = task_run.parameters
    suffix = f"#{p['part'] + 1}/{p['parts']}"
    return short_rollout_name(p)[: 60 - len(suffix)] + suffix


@task(name="rollout-part", task_run_name=part_run_name, **{**CACHED, "cache_key_fn": part_key})
def rollout_part_task(config: dict, checkpoint: str, task: str, purpose: str, condition: str, round_k: int,
                      part: int, parts: int) -> dict:  # fmt: skip
    """One job of a batch (its episodes part, part + parts, ...), run where the task runner put it (a Dask
    worker): the batch's rollouts task then finds them all in the store."""
    result = flywheel.rollout_part(_config(config), checkpoint, task, purpose=purpose, condition=condition,
                                   round_k=round_k, root=data_root_of(config), part=part, parts=parts,
                                   on_progress=progress_log())  # fmt: skip
    say(f"{purpose} {condition} on {task}, part {part + 1} of {parts}: {result['ran']} of {result['episodes']} "
        f"episodes run; batch {result['batch_id']}")  # fmt: skip
    return result


@task(name="select", **CACHED)
def select_task(config: dict, store: str, store_version: int, batch_ids: list[str]) -> dict:
    selection = flywheel.select(store, store_version, sorted(batch_ids), _config(config).flywheel.selection_rule,
                                data_root_of(config))  # fmt: skip
    say(
        f"{selection['episodes']} episodes kept by {selection['rule']} from {len(batch_ids)} batches at store "
        f"v{store_version}; selection {selection['selection_id']}"
    )
    return selection


@task(name="audit-by-replay", **CACHED)
def audit_by_replay_task(config: dict, store: str, store_version: int, batch_ids: list[str], workers: int = 0) -> dict:
    """The lookahead's labels of the batches' unaudited episodes, by deterministic replay (a collection is
    audited when a later round first reads it, not while it runs)."""
    result = flywheel.audit_by_replay(_config(config), store, store_version, sorted(batch_ids), workers,
                                      on_progress=progress_log())  # fmt: skip
    if result["replayed"]:
        say(f"audited {result['replayed']} of {result['episodes']} episodes by replay: {result['decisions']} "
            f"decisions in {result['seconds']:.0f} s")  # fmt: skip
    return result


@task(name="audit-collection", **CACHED)
def audit_collection_task(config: dict, store: str, store_version: int, batch_ids: list[str],
                          audits: list[str] | None = None) -> dict:  # fmt: skip
    """The collecting verifier's ranking quality on its audited collection (Kendall tau with the lookahead).
    `audits`: the replay audits that labelled it (None: audited at collection)."""
    metrics = flywheel.collection_audit(store, store_version, sorted(batch_ids))
    say(f"collecting verifier on {metrics['decisions']} audited decisions: Kendall tau {metrics['kendall_tau']}")
    return metrics


@task(name="materialise", **CACHED)
def materialise_task(config: dict, selection_path: str, selection_id: str, checkpoint: str) -> dict:
    dataset = flywheel.materialise(_config(config), selection_path, checkpoint, data_root_of(config))
    say(
        f"D_auto: {dataset['episodes']} episodes as LeRobot dataset {Path(dataset['auto']).name}; "
        f"training on {Path(dataset['dataset']).name}"
    )
    return dataset


@task(name="finetune", **CACHED)
def finetune_task(config: dict, checkpoint: str, dataset: str) -> dict:
    result = flywheel.finetune(_config(config), checkpoint, dataset, data_root_of(config), on_progress=progress_log())
    say(
        f"fine-tuned {versions.checkpoint_id(checkpoint)} on {Path(dataset).name} -> checkpoint "
        f"{versions.checkpoint_id(result['checkpoint'])}"
    )
    return result


@task(name="report", **CACHED)
def report_task(config: dict, summary: dict) -> dict:
    out = data_root_of(config) / "reports" / f"{summary['config_name']}-{summary['summary_id']}"
    written = write_round_report(summary, out, overlays=_config(config).flywheel.report_overlays)
    say(f"round {summary['round']} report {written['report']}")
    return written


@task(name="experiment-report", **CACHED)
def experiment_report_task(config: dict, experiment: str, evaluated: list[dict], meta: dict) -> dict:
    """Tables, paired differences, calibration (verifier comparison), plots and report.md of one experiment."""
    parsed = _config(config)
    store = evaluated[0]["store"]
    numbers = summarise_conditions(store, evaluated, calibrate=meta.get("calibrate", False),
                                   bins=parsed.experiments.calibration_bins,
                                   pairs=tuple(tuple(p) for p in meta.get("pairs", ())))  # fmt: skip
    summary = {**meta, **numbers, "experiment": experiment, "store": store, "batches": evaluated}
    out = data_root_of(config) / "experiments" / experiment / f"{parsed.name}-{content_hash(summary)}"
    written = write_experiment_report(summary, out)
    say(f"{experiment}: {len(evaluated)} batches compared; report {written['report']}")
    return written


@task(name="train-vgps", **CACHED)
def train_vgps_task(config: dict, checkpoint: str, store: str, store_version: int, batch_ids: list[str]) -> dict:
    """The learned V-GPS-style baseline (IQL on the batches' episodes): its model path."""
    return flywheel.train_value_baseline(_config(config), checkpoint, store, store_version, sorted(batch_ids),
                                         data_root_of(config))  # fmt: skip


@task(name="train-verifier", **CACHED)
def train_verifier_task(config: dict, verifier: str, store: str, store_version: int, batch_ids: list[str],
                        options: dict | None = None, audits: list[str] | None = None) -> dict:  # fmt: skip
    """A learned verifier (foresight, counterfactual) trained on the batches' episodes: its model path, relative to
    the data root. `options`: its fit's options (the counterfactual's `inputs`); `audits`: the replay audits
    that labelled some of the episodes (their labels are inputs too; None: all audited at collection)."""
    model = flywheel.train_learned_verifier(_config(config), verifier, store, store_version, sorted(batch_ids),
                                            data_root_of(config), options)  # fmt: skip
    say(f"{verifier} trained on {len(batch_ids)} batches at store v{store_version}: {model['model']}")
    return model


@task(name="replay-audit", **CACHED)
def replay_audit_task(config: dict, store: str, store_version: int, batch_ids: list[str], verifier: str,
                      params: dict) -> dict:  # fmt: skip
    """A verifier's rank agreement with the lookahead, replayed on the logged decisions of audited batches."""
    metrics = flywheel.replay_audit(_config(config), store, store_version, sorted(batch_ids), verifier, params,
                                    data_root_of(config))  # fmt: skip
    say(f"{verifier} {params} replayed on {metrics['decisions']} decisions: tau {metrics['kendall_tau']}")
    return metrics


@task(name="train-robomonkey", **CACHED)
def train_robomonkey_task(config: dict, checkpoint: str) -> dict:
    """The RoboMonkey-style action scorer (on the pretraining demonstrations): its model path."""
    return flywheel.train_action_scorer(_config(config), checkpoint, data_root_of(config))


@task(name="auto-subsets", **CACHED)
def auto_subsets_task(config: dict, selection_path: str, selection_id: str, checkpoint: str, sizes: list[int]) -> dict:
    """K -> the dataset of the first K verified successes per task (mixed as the fine-tune is configured)."""
    return auto_subsets(_config(config), selection_path, checkpoint, sizes, data_root_of(config))


@task(name="expert-subsets", **CACHED)
def expert_subsets_task(config: dict, checkpoint: str, sizes: list[int], workers: int = 0) -> dict:
    """K -> the dataset of K scripted-expert demonstrations per task on fresh layouts."""
    return expert_subsets(_config(config), checkpoint, sizes, data_root_of(config), workers=workers,
                          on_progress=progress_log())  # fmt: skip
