"""The data flywheel as Prefect flows: the paper's Algorithm 1, one subflow per round.

    flywheel(config):  lineage <- the config's (a new one: checkpoint <- pretrain)
                       for k in 1..target:  checkpoint <- round-k(checkpoint), recorded once in the lineage
    round-k(checkpoint):
        Phase 1   steered rollouts (Best-of-N with the verifier), one task run per sim task
                  -> success filter -> D_auto as a LeRobot dataset (optionally mixed with pretraining data)
        Phase 2   BC fine-tune on D_auto -> checkpoint'
        evaluate  checkpoint and checkpoint', each unsteered and steered, on the fixed evaluation layouts
        report    tables, plots, overlays -> Markdown + Prefect artifacts

Every step is a cached task (tasks/steps.py), so a finished flywheel re-runs in seconds with every task Cached and
a crashed one, run again, continues from the last finished task (a half-finished rollout batch runs only the
episodes it lacks). Each run continues the lineage's recorded rounds (veritas_core/pipeline/lineage.py): a
schedule adds one round a run, and a finished round is never recomputed.
"""

from __future__ import annotations

import base64
import json
import time
from pathlib import Path

from prefect import flow, get_run_logger
from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_table_artifact

from flows.naming import named_after
from tasks.steps import (
    audit_by_replay_task,
    audit_collection_task,
    data_root_of,
    finetune_task,
    materialise_task,
    pretrain_task,
    report_task,
    rollout_part_task,
    rollouts_task,
    select_task,
    train_verifier_task,
    with_results,
)
from veritas_core import code_versions
from veritas_core.analysis import comparison
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, config_hash, config_warnings
from veritas_core.data.store_check import require_whole_store
from veritas_core.hashing import content_hash
from veritas_core.pipeline import versions
from veritas_core.pipeline.flywheel import batch_parts, validation_verdict
from veritas_core.pipeline.lineage import (
    Lineage,
    LineageConflict,
    lineage_config,
    lineage_name,
    results_name,
    round_key,
    write_lineage_files,
)
from veritas_core.staging import SharedRootError, shared_lock_problem
from veritas_core.steering.condition import Condition
from veritas_core.training.finetune import pretraining_dataset
from veritas_core.verifiers.base import verifier_class


def task_runner(experiment: ExperimentConfig):
    """From runtime.task_runner: local threads each driving a spawned process (default), threads in this
    process, or prefect-dask's DaskTaskRunner (a cluster at dask_address, else a LocalCluster on 127.0.0.1)."""
    from prefect.task_runners import ThreadPoolTaskRunner

    runtime = experiment.runtime
    if runtime.task_runner == "dask":
        from prefect_dask import DaskTaskRunner

        if runtime.dask_address:
            # workers elsewhere commit to this data root under its flock locks: where those hold on one machine
            # only, two workers could commit at once, so the run is refused before anything is written
            if problem := shared_lock_problem(experiment.data_root):
                raise SharedRootError(
                    f"runtime.dask_address: {problem}; two workers could commit to the store at once. Put "
                    "runtime.data_root on a filesystem whose locks hold across machines (NFSv4, Lustre, GPFS, "
                    "CephFS), or run without a cluster"
                )
            return DaskTaskRunner(address=runtime.dask_address)
        # No address: a LocalCluster of worker threads in this process (in-process transport: no ports opened).
        return DaskTaskRunner(cluster_kwargs={"n_workers": max(experiment.rollout.workers, 1),
                                              "threads_per_worker": 1, "processes": False,
                                              "dashboard_address": None})  # fmt: skip
    return ThreadPoolTaskRunner(max_workers=max(experiment.rollout.workers, 1))


def submit_rollouts(config: dict, checkpoint: str, task: str, purpose: str, condition: str, round_k: int,
                    workers: int):  # fmt: skip
    """Submit one batch (one sim task, one condition); its future. Under Dask the batch first fans out into jobs
    of rollout.episodes_per_job episodes, one Dask task each, so a cluster with more workers than sim tasks uses
    them; the batch's own task then finds every episode in the store (the same episodes as one process)."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    rollouts = with_results(rollouts_task, root)
    parts = batch_parts(experiment, task, purpose, round_k) if experiment.runtime.task_runner == "dask" else 1
    if parts == 1:
        return rollouts.submit(config, checkpoint, task, purpose, condition, round_k, workers)
    part = with_results(rollout_part_task, root)
    jobs = [part.submit(config, checkpoint, task, purpose, condition, round_k, i, parts) for i in range(parts)]
    return rollouts.submit(config, checkpoint, task, purpose, condition, round_k, workers, wait_for=jobs)


def rollout_workers(experiment: ExperimentConfig) -> int:
    """Processes each rollout task spawns: one under the local runner; none where the runner is the parallelism."""
    return 1 if experiment.runtime.task_runner == "process" and experiment.rollout.workers > 0 else 0


def artifact_key(*parts: object) -> str:
    """Prefect artifact keys are lowercase letters, digits and dashes."""
    text = "-".join(str(p) for p in parts).lower()
    return "".join(c if c.isalnum() else "-" for c in text).strip("-")


@flow(name="flywheel-round", flow_run_name=named_after("flywheel"))
def flywheel_round(config: dict, checkpoint: str, round_k: int, command: str = "",
                   history: list[list] | None = None, earlier: list[str] | None = None,
                   base: str | None = None, results_as: str | None = None) -> dict:  # fmt: skip
    """One round. `history`: [batch id, store version] of the collection batches of the rounds before, the data
    a learned verifier is retrained on (with a plain-policy bootstrap batch in round 1). `earlier`: the earlier
    rounds' collection batches, whose verified successes join D_auto when flywheel.d_auto is cumulative. `base`:
    the lineage's base, which the fine-tune starts from when flywheel.finetune_from is base (else the checkpoint
    that collected). `results_as`: the name its results pointer goes under (pipeline/lineage.py: results_name;
    default the config's name)."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    select, materialise, finetune, report = (
        with_results(t, root) for t in (select_task, materialise_task, finetune_task, report_task)
    )
    workers, tasks = rollout_workers(experiment), experiment.sim.tasks

    def batches(ckpt: str, purpose: str, condition: str, k: int) -> list:
        return [submit_rollouts(config, ckpt, t, purpose, condition, k, workers) for t in tasks]

    # A learned verifier (foresight) is retrained every round on every collection episode so far: the flywheel
    # improves the verifier as well as the policy. Round 1 has only the plain policy's own episodes to learn from.
    steered, learned, collect = "steered", None, "steered"
    history = list(history or [])
    verifier = verifier_class(experiment.verifier.name)
    seconds, clock = {}, time.perf_counter()

    def phase(name: str) -> None:  # wall time per phase (a cached phase takes next to none)
        nonlocal clock
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - clock
        clock = time.perf_counter()

    earlier_audit = None
    if verifier.learned:
        # A verifier trained on simulator labels (counterfactual) learns from audited episodes: its bootstrap draws
        # N candidates and executes the plain policy's own, audited as it runs (it is read at once). A round's
        # collection runs unaudited (the audit never changes a choice, at 3x an episode's cost) and is audited by
        # deterministic replay when a later round first reads its labels: here, before the verifier retrains.
        plain = str(Condition.of("first_sample", n=experiment.steer.n, audit=True)) if verifier.sim_labels else "base"
        if not history:
            bootstrap = [f.result() for f in batches(checkpoint, "collect", plain, round_k)]
            history = [[b["batch_id"], b["store_version"]] for b in bootstrap]
            phase("collection")
        store_path, audits = str(root / "store"), None
        if verifier.sim_labels:
            replay = with_results(audit_by_replay_task, root)
            pool = experiment.rollout.workers if workers else 0
            replays = [f.result() for f in [replay.submit(config, store_path, v, [b], pool) for b, v in history]]
            audits = sorted(r["audit_id"] for r in replays if r["audit_id"]) or None
            if round_k > 1:  # the last round's collection, audited only now: its collecting verifier's ranking
                last = history[-len(tasks) :]  # history: the bootstrap, then each round's batches, one per task
                last_audits = sorted(r["audit_id"] for r in replays[-len(tasks) :] if r["audit_id"]) or None
                earlier_audit = {"round": round_k - 1} | with_results(audit_collection_task, root)(
                    config, store_path, max(v for _, v in last), [b for b, _ in last], last_audits
                )
        # read at the version the batches were committed in, not the latest (which a rerun's later commits move):
        # the same history is the same cached model
        learned = with_results(train_verifier_task, root)(config, experiment.verifier.name, store_path,
                                                           max(v for _, v in history),
                                                           [batch for batch, _ in history], None, audits)  # fmt: skip
        steered = collect = str(Condition.of("steered", model=learned["model"]))
        phase("verifier")

    # Phase 1: steered rollouts with the current generator, then success filtering into D_auto
    collected = [f.result() for f in batches(checkpoint, "collect", collect, round_k)]
    phase("collection")
    store = collected[0]["store"]
    pooled = [b["batch_id"] for b in collected] + (list(earlier or []) if experiment.flywheel.d_auto == "cumulative"
                                                   else [])  # fmt: skip
    selection = select(config, store, max(b["store_version"] for b in collected), pooled)
    dataset, tuned = None, checkpoint
    start = checkpoint
    if experiment.flywheel.finetune_from == "base":
        if base is None:  # never fine-tune the parent silently where the config asks for the base
            raise ValueError("flywheel.finetune_from is base: flywheel_round needs the lineage's base (`base`)")
        start = base
    if selection["episodes"]:
        dataset = materialise(config, selection["path"], selection["selection_id"], start)
        # Phase 2: behaviour cloning on D_auto
        tuned = finetune(config, start, dataset["dataset"])["checkpoint"]
    phase("finetune")
    validation, kept, validated = None, tuned, []
    if tuned != checkpoint and experiment.finetune.validation_episodes_per_task:
        # model selection on fresh collection layouts, never evaluation ones: the next round collects with the
        # fine-tune only where it kept its parent's level there
        parent_v, tuned_v = ([f.result() for f in batches(c, "validate", "base", round_k)] for c in (checkpoint, tuned))
        validated = parent_v + tuned_v
        validation = validation_verdict(parent_v, tuned_v)
        paired = comparison.paired_differences(store, *validation["batches"].values())
        validation["difference"] = paired.get("overall")  # fine-tuned - parent, the interval a reader weighs it by
        kept = tuned if validation["keep"] else checkpoint
        phase("validation")

    # Evaluation: before and after, unsteered and steered, on the same layouts and sampling seeds
    conditions = ["base"] + ([steered] if experiment.flywheel.evaluate_steered else [])
    labels = {(tuned, "base"): "fine-tuned", (tuned, steered): "fine-tuned + steered"}
    # not fine-tuned (no verified success to tune on): the checkpoint is only the base
    labels |= {(checkpoint, "base"): "base", (checkpoint, steered): "steered"}
    futures = {labels[(c, cond)]: batches(c, "eval", cond, 0) for c in dict.fromkeys([checkpoint, tuned])
               for cond in conditions}  # fmt: skip
    evaluated = [b | {"label": label} for label, fs in futures.items() for b in (f.result() for f in fs)]
    phase("evaluation")
    ids = {label: [b["batch_id"] for b in evaluated if b["label"] == label] for label in futures}
    differences = {}
    if tuned != checkpoint:
        differences["fine-tuned - base"] = comparison.paired_differences(store, ids["base"], ids["fine-tuned"])
    if "steered" in ids:
        differences["steered - base"] = comparison.paired_differences(store, ids["base"], ids["steered"])
    if "fine-tuned + steered" in ids:
        differences["fine-tuned + steered - base"] = comparison.paired_differences(
            store, ids["base"], ids["fine-tuned + steered"]
        )

    summary = {
        "round": round_k, "config_name": experiment.name, "config_hash": config_hash(experiment),
        "code_version": versions.code_version(), "planner": experiment.planner.kind
        + (" (VLM stand-in)" if experiment.planner.kind == "offline" else ""),
        "verifier": experiment.verifier.name, "n": experiment.steer.n, "exec_horizon": experiment.steer.exec_horizon,
        "collect": collected, "selection": selection, "eval": comparison.success_table(evaluated),
        "eval_batches": evaluated, "differences": differences,
        "eval_episodes_per_task": experiment.evaluate.episodes_per_task, "eval_seed": experiment.evaluate.seed,
        "split": experiment.evaluate.split, "checkpoint_in": checkpoint, "checkpoint_out": kept,
        "fine_tuned": tuned, "validation": validation,
        "dataset": dataset or {"auto": "none (no verified successes: not fine-tuned)", "dataset": "none"},
        "store": store, "store_version": max(b["store_version"] for b in collected + evaluated + validated),
        "mcap_dir": str(root / "mcap"), "command": command, "learned_verifier": learned,
        # a sim-labelled collection is audited by replay when the next round starts, and reported in its summary
        "collection_audit": None, "earlier_collection_audit": earlier_audit,
        "d_auto_rule": experiment.flywheel.d_auto,
    }  # fmt: skip
    if tuned != checkpoint and start != checkpoint:  # only then: a parent-started round's summary id is as it was
        summary["finetuned_from"] = start
    summary["summary_id"] = content_hash(summary)
    written = report(config, summary)
    publish(summary, written, round_k)
    pointer = {"results": str(Path(written["report"]).parent / "summary.json"), "report": written["report"]}
    atomic_write_bytes(root / "experiments" / "flywheel" / f"latest-{results_as or experiment.name}.json",
                       json.dumps(pointer).encode())  # fmt: skip
    return {"round": round_k, "checkpoint": kept, "report": written["report"], "summary": summary,
            "history": history + [[b["batch_id"], b["store_version"]] for b in collected],
            "collected": [b["batch_id"] for b in collected], "phase_seconds": seconds}  # fmt: skip


def table_rows(table: dict[str, dict[str, dict]]) -> list[dict]:
    return [{"condition": label, "task": task, "success": round(r["rate"], 3), "ci95_low": round(r["ci95_low"], 3),
             "ci95_high": round(r["ci95_high"], 3), "episodes": r["trials"]}
            for label, per_task in table.items() for task, r in per_task.items()]  # fmt: skip


def publish(summary: dict, written: dict, round_k: int) -> None:
    """Per round in the Prefect UI: the success table, the report (plot inlined), and links to the data."""
    name = summary["config_name"]
    create_table_artifact(
        key=artifact_key(name, "round", round_k, "success"),
        table=table_rows(summary["eval"]),
        description=f"Round {round_k}: success per task and condition, 95% Clopper-Pearson",
    )
    markdown = written["markdown"]
    if written.get("plot"):  # the UI cannot read local files: inline the plot
        encoded = base64.b64encode(Path(written["plot"]).read_bytes()).decode()
        markdown = (
            markdown.replace("(success.png)", f"(data:image/png;base64,{encoded})")
            + f"\n\nReport on disk: `{written['report']}`\n"
        )
    create_markdown_artifact(key=artifact_key(name, "round", round_k, "report"), markdown=markdown,
                             description=f"Round {round_k} report")  # fmt: skip
    links = {"report": written["report"], "checkpoint": summary["checkpoint_out"],
             "dataset": summary["dataset"]["dataset"], "mcap": summary["mcap_dir"],
             "store": summary["store"]}  # fmt: skip
    for what, path in links.items():
        if path and Path(path).exists():
            create_link_artifact(key=artifact_key(name, "round", round_k, what, "link"),
                                 link=Path(path).resolve().as_uri(), link_text=f"{what}: {path}")  # fmt: skip


def round_code(experiment: ExperimentConfig) -> dict:
    """The code versions a round's cached steps are keyed on (tasks/steps.py): a finished round is walked again
    only while these are unchanged, so that walking it is all Cached and never recomputes it under other code."""
    verifier = experiment.verifier.name
    steps = {step: versions.code_version(step) for step in versions.DECLARED_STEPS} | code_versions.ROUND_KEY_FIXED
    code = {"steps": steps,
            "rollouts": sorted({versions.rollout_code(verifier), versions.rollout_code(verifier, audit=True),
                                versions.rollout_code("first_sample"),
                                versions.rollout_code("first_sample", audit=True)})}  # fmt: skip
    if verifier_class(verifier).sim_labels:
        # Since 2026-12-22 a sim-labelled round collects unaudited (audited by replay in the next round): other
        # batches than the rounds recorded before ran, so those are kept as recorded rather than walked again
        code["collection_audit"] = "replay"
    return code


@flow(name="flywheel", flow_run_name=named_after("flywheel"))
def flywheel(config: dict, command: str = "", until: int | None = None, add: int | None = None,
             lineage: str | None = None, allow_config_change: bool = False) -> dict:  # fmt: skip
    """Algorithm 1, continuing the config's lineage (veritas_core/pipeline/lineage.py): until it has `until` rounds
    (default flywheel.rounds), or `add` more than it had when this run started (a schedule adds one a run). Round
    k+1 fine-tunes round k's recorded checkpoint; finished rounds are walked again (all Cached) or, where their
    keys changed, kept as recorded."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    require_whole_store(root / "store")  # fail fast, naming the damaged file, before hours of work
    line = Lineage(root, lineage_name(experiment, lineage))
    target = line.target(until, add, experiment.flywheel.rounds)  # before the lock: see Lineage.target
    logger = get_run_logger()
    for warning in config_warnings(experiment):  # a deployment's runs have no terminal: say it in the run's log
        logger.warning(warning)
    rounds, kept, added = [], [], []
    with line.hold(target, on_wait=logger.info):
        manifest = line.load()
        if manifest is None:
            manifest = line.start(experiment, with_results(pretrain_task, root)(config))
        else:
            changes = line.check_config(experiment, allow_config_change)
            if changes:
                logger.warning(f"lineage {line.name}: continuing under a new config ({'; '.join(changes)})")
            if not (Path(manifest["base_checkpoint"]) / "model.safetensors").is_file():
                # deleted to free disk: pretraining rebuilds it under its id, unless its recipe moved since
                rebuilt = with_results(pretrain_task, root)(config)
                if Path(rebuilt) != Path(manifest["base_checkpoint"]):
                    raise LineageConflict(f"lineage {line.name}: its base {manifest['base_checkpoint']} is gone and "
                                          f"pretraining now builds another ({rebuilt}); restore the base or start "
                                          "another lineage with --lineage NAME")  # fmt: skip
        checkpoint, history, earlier = manifest["base_checkpoint"], [], []
        if experiment.finetune.mix_pretrain_fraction > 0:
            # a policy not pretrained here has no pretraining data this project knows: refused before any episode
            # runs, not after the collection (its message names finetune.mix_dataset)
            pretraining_dataset(experiment, checkpoint)
        code = round_code(experiment)
        for k in range(1, target + 1):
            recorded = manifest["rounds"][k - 1] if k <= len(manifest["rounds"]) else None
            key = round_key(experiment, checkpoint, k, history, earlier, code)
            if recorded is not None and recorded["round_key"] != key:
                # other code or config than it ran with: its record stands, and the lineage continues from it
                logger.info(f"lineage {line.name}: round {k} finished under other code or config; its recorded "
                            f"checkpoint {versions.checkpoint_id(recorded['checkpoint_out'])} stands")  # fmt: skip
                result = {key_: recorded[key_] for key_ in ("round", "report", "history", "collected")} | {
                    "checkpoint": recorded["checkpoint_out"]}  # fmt: skip
                kept.append(k)
            else:
                result = flywheel_round.with_options(task_runner=task_runner(experiment))(
                    config, checkpoint, k, command, history, earlier, manifest["base_checkpoint"],
                    results_name(experiment, line.name),
                )  # fmt: skip
                if recorded is None:
                    line.record({
                        "round": k, "checkpoint_in": checkpoint, "checkpoint_out": result["checkpoint"],
                        "report": result["report"], "summary": str(Path(result["report"]).parent / "summary.json"),
                        "history": result["history"], "collected": result["collected"], "round_key": key,
                        "config": lineage_config(experiment),
                        "config_hash": config_hash(experiment), "code_version": versions.code_version(),
                        "phase_seconds": result["phase_seconds"], "command": command,
                    })  # fmt: skip
                    added.append(k)
                    publish_lineage(line, experiment)
            rounds.append({key_: result[key_] for key_ in ("round", "checkpoint", "report")})
            checkpoint, history, earlier = result["checkpoint"], result["history"], earlier + result["collected"]
    written = publish_lineage(line, experiment) if not added else None
    return {"checkpoint": checkpoint, "rounds": rounds, "lineage": line.name, "added": added, "kept": kept,
            "lineage_report": written["report"] if written else str(line.folder / "report.md")}  # fmt: skip


def publish_lineage(line: Lineage, experiment: ExperimentConfig) -> dict:
    """The lineage's report (success per round, plot) on disk and as one Prefect artifact, and its summary (with
    every round compared with the base and with round 1) where `veritas experiment results` finds it; all redrawn
    every round."""
    written = write_lineage_files(line, experiment.evaluate.episodes_per_task)
    markdown = written["markdown"]
    if written.get("plot"):
        encoded = base64.b64encode(Path(written["plot"]).read_bytes()).decode()
        markdown = markdown.replace("(lineage.png)", f"(data:image/png;base64,{encoded})")
    create_markdown_artifact(key=artifact_key("lineage", line.name),
                             markdown=markdown + f"\nOn disk: `{written['report']}`\n",
                             description=f"Lineage {line.name}: success per round")  # fmt: skip
    return written


def flywheel_deployment(experiment: ExperimentConfig, cron: str, name: str | None = None):
    """The flywheel on a cron schedule, each run adding one round to the config's lineage (`veritas schedule`)."""
    return flywheel.to_deployment(name=name or f"{experiment.name}-flywheel", cron=cron,
                                  parameters={"config": experiment.model_dump(mode="json"), "add": 1},
                                  description=experiment.description or None)  # fmt: skip


@flow(name="pretrain", flow_run_name=named_after("pretrain"))
def pretrain_flow(config: dict) -> str:
    return with_results(pretrain_task, data_root_of(config))(config)


@flow(name="evaluate", flow_run_name=named_after("evaluate"))
def evaluate_flow(config: dict, checkpoint: str | None = None) -> dict:
    """Any checkpoint (default: the base), unsteered and steered, on the evaluation layouts."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    checkpoint = checkpoint or with_results(pretrain_task, root)(config)
    conditions = ["base"] + (["steered"] if experiment.flywheel.evaluate_steered else [])
    runner_workers = rollout_workers(experiment)
    futures = {cond: [submit_rollouts(config, checkpoint, t, "eval", cond, 0, runner_workers)
                      for t in experiment.sim.tasks] for cond in conditions}  # fmt: skip
    evaluated = [b | {"label": cond} for cond, fs in futures.items() for b in (f.result() for f in fs)]
    table = comparison.success_table(evaluated)
    create_table_artifact(key=artifact_key(experiment.name, "evaluate", versions.checkpoint_id(checkpoint)),
                          table=table_rows(table))  # fmt: skip
    return {"checkpoint": checkpoint, "success": table}
