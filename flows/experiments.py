"""The paper's experiments (Sections 5.2-5.5) as flows over the same cached tasks as the flywheel.

Each evaluates conditions (see `veritas_core.steering.conditions.steer_settings`) on the fixed evaluation layouts, one
rollout task per (condition, sim task), then writes a report with a table, paired differences against the plain
policy, plots, and a Prefect table + Markdown artifact:
- `verifiers`: base vs each verifier at the config's N (experiments.verifiers), with calibration: how well each
  verifier's episode score predicts success (AUROC, reliability plot);
- `n-sweep`: the config's verifier at N in experiments.n_values (N = 1 is the plain policy);
- `horizon-sweep`: the config's verifier at execution horizons experiments.horizons;
- `rounds`: the flywheel (flywheel.rounds rounds), base / steered / fine-tuned / fine-tuned + steered per round;
- `data-scaling`: autonomous against scripted fine-tuning data at K trajectories per task;
- `finetune-recipes`: round 1's collection fine-tuned by each named recipe (veritas_core/training/recipes.py).
"""

from __future__ import annotations

import json
import shlex
from pathlib import Path

from prefect import flow
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from flows.flywheel import artifact_key, flywheel, rollout_workers, submit_rollouts, table_rows, task_runner
from flows.naming import named_after
from tasks.steps import (
    auto_subsets_task,
    data_root_of,
    experiment_report_task,
    expert_subsets_task,
    finetune_task,
    materialise_task,
    pretrain_task,
    replay_audit_task,
    select_task,
    train_robomonkey_task,
    train_verifier_task,
    train_vgps_task,
    with_results,
)
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, config_hash
from veritas_core.pipeline import versions
from veritas_core.pipeline.lineage import lineage_named_by_config
from veritas_core.steering.condition import Condition
from veritas_core.steering.conditions import steer_settings
from veritas_core.training.recipes import recipe


def evaluate_conditions(config: dict, checkpoint: str, conditions: list[str],
                        labels: dict[str, str] | None = None) -> list[dict]:  # fmt: skip
    """One rollout task per (condition, sim task) on the evaluation layouts; every condition is checked first so
    a typo fails before any episode runs. `labels` renames conditions in the tables (default: the condition)."""
    labels = labels or {}
    experiment = ExperimentConfig.model_validate(config)
    for condition in conditions:
        steer_settings(experiment, checkpoint, condition, None, {})
    workers = rollout_workers(experiment)
    futures = {c: [submit_rollouts(config, checkpoint, t, "eval", c, 0, workers) for t in experiment.sim.tasks]
               for c in conditions}  # fmt: skip
    return [
        b | {"label": labels.get(c, default_label(c))} for c, fs in futures.items() for b in (f.result() for f in fs)
    ]


def default_label(condition: str) -> str:
    """A condition's name in tables: the condition, less an `audit=false` that only saves the audit's cost (a
    comparison that audits its conditions can leave the audit off where its rank agreement is not needed)."""
    parsed = Condition.parse(condition)
    return str(parsed.without("audit") if parsed.audit is False else parsed)


def report_experiment(config: dict, name: str, checkpoint: str, evaluated: list[dict], description: str,
                      command: str, calibrate: bool = False, pairs: list[list[str]] | None = None,
                      extra: dict | None = None) -> dict:  # fmt: skip
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    meta = {"config_name": experiment.name, "config_hash": config_hash(experiment),
            "code_version": versions.code_version(),
            "checkpoint": checkpoint, "episodes_per_task": experiment.evaluate.episodes_per_task,
            "eval_seed": experiment.evaluate.seed, "split": experiment.evaluate.split,
            "description": description, "calibrate": calibrate,
            "planner": experiment.planner.kind + (" (VLM stand-in)" if experiment.planner.kind == "offline" else ""),
            "command": command or f"veritas experiment run {name} -c CONFIG (config {experiment.name})"}  # fmt: skip
    if pairs:  # extra paired differences (a - b) besides each condition against the reference
        meta["pairs"] = [list(p) for p in pairs]
    meta.update(extra or {})  # e.g. the audit's input ablations
    written = with_results(experiment_report_task, root)(config, name, evaluated, meta)
    results = json.loads(Path(written["results"]).read_text())
    latest = root / "experiments" / name / f"latest-{experiment.name}.json"
    atomic_write_bytes(latest, json.dumps({"results": written["results"], "report": written["report"]}).encode())
    create_table_artifact(key=artifact_key(experiment.name, "experiment", name), table=table_rows(results["table"]),
                          description=f"{name}: success per task and condition, 95% Clopper-Pearson")  # fmt: skip
    create_markdown_artifact(key=artifact_key(experiment.name, "experiment", name, "report"),
                             markdown=written["markdown"],
                             description=f"{name} report ({written['report']})")  # fmt: skip
    return written | {"table": results["table"]}


def _base_checkpoint(config: dict, checkpoint: str | None) -> str:
    return checkpoint or with_results(pretrain_task, data_root_of(config))(config)


def collection_batches(config: dict, checkpoint: str) -> list[dict]:
    """The offline data of the learned verifiers: the plain policy on the collection layouts
    (rollout.episodes_per_task per task, disjoint from the evaluation layouts), with their success labels."""
    experiment = ExperimentConfig.model_validate(config)
    workers = rollout_workers(experiment)
    futures = [submit_rollouts(config, checkpoint, t, "collect", "base", 0, workers) for t in experiment.sim.tasks]
    return [f.result() for f in futures]


def audited_collection_batches(config: dict, checkpoint: str) -> list[dict]:
    """The counterfactual student's data: the plain policy on the collection layouts, drawing the config's N
    candidates at every decision (it executes the first: the plain policy's own sample) with the audit on, so the
    privileged lookahead's potential of every candidate is logged as its label. Collection layouts only."""
    experiment = ExperimentConfig.model_validate(config)
    workers = rollout_workers(experiment)
    condition = str(Condition.of("first_sample", n=experiment.steer.n, audit=True))
    futures = [submit_rollouts(config, checkpoint, t, "collect", condition, 0, workers) for t in experiment.sim.tasks]
    return [f.result() for f in futures]


def relative_to_root(path: str, config: dict) -> str:
    """A model file as conditions name it: relative to the data root (batch ids and reports stay the same
    wherever the data root is)."""
    root = data_root_of(config).resolve()
    resolved = Path(path).resolve()
    return str(resolved.relative_to(root)) if resolved.is_relative_to(root) else str(resolved)


def audited(config: dict) -> dict:
    """The config with verifier.audit on: every steered condition logs the privileged lookahead's potentials."""
    return {**config, "verifier": {**config.get("verifier", {}), "audit": True}}


@flow(name="experiment-verifiers", flow_run_name=named_after("experiment-verifiers"))
def verifier_comparison(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    checkpoint = _base_checkpoint(config, checkpoint)
    if experiment.experiments.audit:
        config = audited(config)
    conditions, labels = list(experiment.experiments.verifiers), {}
    extra = experiment.experiments
    batches = collection_batches(config, checkpoint) if extra.vgps or extra.foresight else []
    if batches:
        store, version = batches[0]["store"], max(b["store_version"] for b in batches)
        ids = [b["batch_id"] for b in batches]
    if extra.foresight:  # the learned object-centric forecast, trained on the plain policy's collection episodes
        model = with_results(train_verifier_task, root)(config, "foresight", store, version, ids)["model"]
        foresight = Condition.of("foresight", model=model)
        condition = str(foresight if extra.foresight_audit else foresight.with_options(audit=False))
        conditions.append(condition)
        labels[condition] = "foresight"
    if extra.counterfactual:  # the student of the lookahead's outcomes (simulator labels), per selection rule
        audited_batches = audited_collection_batches(config, checkpoint)
        labelled = (audited_batches[0]["store"], max(b["store_version"] for b in audited_batches),
                    [b["batch_id"] for b in audited_batches])  # fmt: skip
        trained = with_results(train_verifier_task, root)(config, "counterfactual", *labelled)
        for i, rule in enumerate(extra.counterfactual_rules):  # the first rule audited, the others need not be
            student = Condition.of("counterfactual", model=trained["model"], rule=rule)
            condition = str(student.with_options(audit=False) if i else student)
            conditions.append(condition)
            labels[condition] = "counterfactual" + ("" if rule == "conservative" else f" ({rule})")
    if extra.vgps:  # the learned V-GPS baseline, on the same episodes
        vgps = with_results(train_vgps_task, root)(config, checkpoint, store, version, ids)
        condition = str(Condition.of("vgps", model=relative_to_root(vgps["model"], config), beta=extra.vgps_beta))
        conditions.append(condition)
        labels[condition] = "vgps"
    if extra.robomonkey:  # proposals around the samples, ranked by a scorer fit to the demos
        scorer = with_results(train_robomonkey_task, root)(config, checkpoint)
        condition = str(
            Condition.of("robomonkey", model=relative_to_root(scorer["model"], config), k=extra.robomonkey_k)
        )
        conditions.append(condition)
        labels[condition] = "robomonkey"
    evaluated = evaluate_conditions(config, checkpoint, conditions, labels)
    description = (f"Verifier comparison at N = {experiment.steer.n}, H_exec = {experiment.steer.exec_horizon}: "
                   f"{', '.join(labels.get(c, c) for c in conditions)}.")  # fmt: skip
    ablations = {}
    if extra.counterfactual and extra.audit:
        ablations["ablations"] = input_ablations(config, labelled, evaluated, model if extra.foresight else None)
    return report_experiment(config, "verifiers", checkpoint, evaluated, description, command, calibrate=True,
                             extra=ablations)  # fmt: skip


def input_ablations(config: dict, labelled: tuple, evaluated: list[dict], foresight: str | None) -> dict:
    """The audit's input ablations: the student retrained without each input group of
    experiments.counterfactual_ablations, the full student, and foresight (own-log labels, the same inputs bar the
    grasp group), all replayed with rule argmax on the same decisions, the audited evaluation episodes of the
    student's first rule."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    train, replay = with_results(train_verifier_task, root), with_results(replay_audit_task, root)
    rule = experiment.experiments.counterfactual_rules[0]
    first = "counterfactual" + ("" if rule == "conservative" else f" ({rule})")
    on = [b for b in evaluated if b["label"] == first]
    decisions = (on[0]["store"], max(b["store_version"] for b in on), [b["batch_id"] for b in on])
    out = {"decisions_of": first, "rule": "argmax", "inputs": {}}
    for inputs in ("full", *experiment.experiments.counterfactual_ablations):
        model = train(config, "counterfactual", *labelled, options=None if inputs == "full" else {"inputs": inputs})
        out["inputs"][f"counterfactual inputs={inputs}"] = replay(
            config, *decisions, "counterfactual", {"model": model["model"], "rule": "argmax"})  # fmt: skip
    if foresight:
        out["inputs"]["foresight"] = replay(config, *decisions, "foresight", {"model": foresight})
    return out


def _sweep(config: dict, checkpoint: str | None, command: str, name: str, conditions: list[str],
           description: str, pairs: list[list[str]] | None = None) -> dict:  # fmt: skip
    """Evaluate `conditions` of the base (or given) checkpoint and report them: what both sweeps do."""
    checkpoint = _base_checkpoint(config, checkpoint)
    evaluated = evaluate_conditions(config, checkpoint, conditions)
    return report_experiment(config, name, checkpoint, evaluated, description, command, pairs=pairs)


@flow(name="experiment-n-sweep", flow_run_name=named_after("experiment-n-sweep"))
def n_sweep(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    experiment = ExperimentConfig.model_validate(config)
    values = experiment.experiments.n_values
    conditions = ["base" if n == 1 else str(Condition.of("steered", n=n)) for n in values]
    description = f"{experiment.verifier.name} at N = {', '.join(map(str, values))} (N = 1 is the plain policy)."
    return _sweep(config, checkpoint, command, "n-sweep", conditions, description)


@flow(name="experiment-horizon-sweep", flow_run_name=named_after("experiment-horizon-sweep"))
def horizon_sweep(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    experiment = ExperimentConfig.model_validate(config)
    values = experiment.experiments.horizons
    # The horizon changes the plain policy too (open-loop for longer), so each steered:h=H is paired with the
    # plain policy at H ("base" is the plain policy at the config's horizon).
    plain = {h: "base" if h == experiment.steer.exec_horizon else str(Condition.of("base", h=h)) for h in values}
    steered = {h: str(Condition.of("steered", h=h)) for h in values}
    conditions = list(dict.fromkeys(["base"] + [c for h in values for c in (plain[h], steered[h])]))
    pairs = [[steered[h], plain[h]] for h in values]
    description = (f"{experiment.verifier.name} at N = {experiment.steer.n} with execution horizons "
                   f"{', '.join(map(str, values))}, each beside the plain policy at that horizon ('base' executes "
                   f"{experiment.steer.exec_horizon} steps per chunk).")  # fmt: skip
    return _sweep(config, checkpoint, command, "horizon-sweep", conditions, description, pairs)


def experiment_lineage(experiment: ExperimentConfig) -> str:
    """The lineage an experiment's rounds run in: its own, named by what its rounds compute, so that a profile's
    rounds under other settings (another verifier collecting, say) never meet another lineage's config, and the
    experiments that read one config's rounds (rounds, finetune-recipes) share them."""
    return lineage_named_by_config(experiment, "rounds")


@flow(name="experiment-rounds", flow_run_name=named_after("experiment-rounds"))
def rounds_experiment(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    """The flywheel's rounds side by side: per round, base / steered / fine-tuned / fine-tuned + steered."""
    experiment = ExperimentConfig.model_validate(config)
    run = flywheel.with_options(task_runner=task_runner(experiment))
    result = run(config, until=experiment.flywheel.rounds, lineage=experiment_lineage(experiment))
    evaluated = []
    for r in result["rounds"]:
        summary = json.loads((Path(r["report"]).parent / "summary.json").read_text())
        evaluated += [b | {"label": f"round {r['round']}: {b['label']}"} for b in summary["eval_batches"]
                      if r["round"] == 1 or b["label"].startswith("fine-tuned")]  # fmt: skip
    last = experiment.flywheel.rounds
    description = f"{last} flywheel rounds; round k's base is round k-1's fine-tuned checkpoint."
    # distillation: the last round's policy unsteered against round 1's steered policy, on the same episodes
    # (only where round 1 was evaluated steered: flywheel.evaluate_steered=false leaves it out)
    labels = {b["label"] for b in evaluated}
    pairs = [p for p in [[f"round {last}: fine-tuned", "round 1: steered"]] if set(p) <= labels]
    return report_experiment(config, "rounds", result["checkpoint"], evaluated, description, command, pairs=pairs)


@flow(name="experiment-data-scaling", flow_run_name=named_after("experiment-data-scaling"))
def data_scaling(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    """Fine-tune on K autonomous verified trajectories per task versus K scripted-expert ones, K in
    experiments.data_sizes; evaluate every checkpoint unsteered on the same layouts."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    checkpoint = _base_checkpoint(config, checkpoint)
    select, finetune = (with_results(t, root) for t in (select_task, finetune_task))
    workers, sizes = rollout_workers(experiment), list(experiment.experiments.data_sizes)
    # A larger K needs more verified successes than one flywheel round collects: collect more episodes of the
    # same kind (same layouts first, so the round's batch is a prefix of this one's layouts).
    per_task = experiment.experiments.scaling_collect_per_task or experiment.rollout.episodes_per_task
    collect = {**config, "rollout": {**config.get("rollout", {}), "episodes_per_task": per_task}}
    collected = [f.result() for f in [submit_rollouts(collect, checkpoint, t, "collect", "steered", 0, workers)
                                      for t in experiment.sim.tasks]]  # fmt: skip
    selection = select(collect, collected[0]["store"], max(b["store_version"] for b in collected),
                       [b["batch_id"] for b in collected])  # fmt: skip
    auto = with_results(auto_subsets_task, root)(config, selection["path"], selection["selection_id"], checkpoint,
                                                 sizes)  # fmt: skip
    demo_workers = experiment.rollout.workers if experiment.runtime.task_runner == "process" else 0
    expert = with_results(expert_subsets_task, root)(config, checkpoint, sizes, demo_workers)
    tuned, labels = {}, {}
    for k in sizes:
        for source, subsets in (("auto", auto), ("expert", expert)):
            if subsets[str(k)]["dataset"]:
                got = min(subsets[str(k)]["per_task"].values(), default=0)
                label = labels[source, k] = f"{source} K={k}" + ("" if got >= k else f" (only {got} for some task)")
                tuned[label] = finetune(config, checkpoint, subsets[str(k)]["dataset"])["checkpoint"]
    evaluated = evaluate_conditions(config, checkpoint, ["base"])
    for label, ckpt in tuned.items():
        evaluated += [b | {"label": label} for b in evaluate_conditions(config, ckpt, ["base"])]
    description = (f"Fine-tuned on K trajectories per task (K = {', '.join(map(str, sizes))}): autonomous "
                   f"verified successes ({selection['episodes']} kept of {per_task} steered episodes per task on "
                   f"{len(experiment.sim.tasks)} tasks, {experiment.verifier.name}, N = {experiment.steer.n}) versus "
                   "scripted-expert demonstrations; each evaluated unsteered. "
                   f"Pretraining mix {experiment.finetune.mix_pretrain_fraction}.")  # fmt: skip
    # the comparison the experiment is for: autonomous against scripted data at each K, on the same layouts
    pairs = [[labels["auto", k], labels["expert", k]] for k in sizes if {("auto", k), ("expert", k)} <= set(labels)]
    return report_experiment(config, "data-scaling", checkpoint, evaluated, description, command, pairs=pairs)


@flow(name="experiment-finetune-recipes", flow_run_name=named_after("experiment-finetune-recipes"))
def finetune_recipes(config: dict, checkpoint: str | None = None, command: str = "") -> dict:
    """Phase 2 by each recipe of experiments.finetune_recipes (veritas_core/training/recipes.py) on round 1's one
    collection: every tuned policy evaluated unsteered on round 1's evaluation layouts and sampling seeds, paired
    with the base and with the base steered (what the fine-tune is to keep), and its distillation efficiency."""
    experiment = ExperimentConfig.model_validate(config)
    root = data_root_of(config)
    first = flywheel.with_options(task_runner=task_runner(experiment))(
        config, until=1, lineage=experiment_lineage(experiment)
    )
    summary = json.loads((Path(first["rounds"][0]["report"]).parent / "summary.json").read_text())
    base, collect = summary["checkpoint_in"], summary["collect"]
    store, version = summary["store"], max(b["store_version"] for b in collect)
    evaluated = [b for b in summary["eval_batches"] if b["label"] in ("base", "steered")]
    select, materialise, finetune = (with_results(t, root) for t in (select_task, materialise_task, finetune_task))
    recipes = {}
    for name in experiment.experiments.finetune_recipes:
        chosen = recipe(name)
        variant = chosen.apply(config)
        selection = select(variant, store, version, [b["batch_id"] for b in collect])
        resolved = ExperimentConfig.model_validate(variant)
        entry = {"description": chosen.description, "finetune": resolved.finetune.model_dump(mode="json"),
                 "selection_rule": selection["rule"], "action_labels": resolved.flywheel.action_labels,
                 "kept": selection["episodes"]}  # fmt: skip
        recipes[name] = entry
        if not selection["episodes"]:
            continue
        dataset = materialise(variant, selection["path"], selection["selection_id"], base)
        entry["checkpoint"] = tuned = finetune(variant, base, dataset["dataset"])["checkpoint"]
        evaluated += [b | {"label": f"recipe {name}"} for b in evaluate_conditions(variant, tuned, ["base"])]
    rates = {label: sum(b["successes"] for b in evaluated if b["label"] == label)
             / max(sum(b["trials"] for b in evaluated if b["label"] == label), 1)
             for label in {b["label"] for b in evaluated}}  # fmt: skip
    for name, entry in recipes.items():
        gap = rates.get("steered", 0.0) - rates["base"]
        tuned = rates.get(f"recipe {name}")
        # undefined where steering found nothing over the base: there is nothing to distil
        entry["distillation_efficiency"] = (tuned - rates["base"]) / gap if tuned is not None and gap > 0 else None
    labels = {b["label"] for b in evaluated}
    pairs = [[f"recipe {name}", "steered"] for name in recipes if {f"recipe {name}", "steered"} <= labels]
    description = (f"Round 1's collection ({sum(b['trials'] for b in collect)} episodes, {experiment.verifier.name} "
                   f"steering, N = {experiment.steer.n}) fine-tuned from the base by each recipe; each evaluated "
                   "unsteered on round 1's evaluation layouts. Distillation efficiency: (recipe - base) / (steered - "
                   "base), point estimates, undefined (-) where steered is not above base.")  # fmt: skip
    return report_experiment(config, "finetune-recipes", base, evaluated, description, command, pairs=pairs,
                             extra={"recipes": recipes, "lineage": first["lineage"]})  # fmt: skip


EXPERIMENTS = {"verifiers": verifier_comparison, "n-sweep": n_sweep, "horizon-sweep": horizon_sweep,
               "rounds": rounds_experiment, "data-scaling": data_scaling,
               "finetune-recipes": finetune_recipes}  # fmt: skip


def command_line(name: str, config_path: str, overrides: list[str]) -> str:
    return " ".join(["veritas experiment run", name, "-c", shlex.quote(config_path),
                     *(f"--set {shlex.quote(o)}" for o in overrides)])  # fmt: skip
