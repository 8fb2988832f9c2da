"""Results the repository can show: small summaries of every experiment under `results/`, the headline figures,
and the README's results section rendered from those files alone.

`collect(experiments_root, results_dir)` turns each experiment's latest output (its full results.json, with
batches and store paths) into `results/<experiment>-<config>.json`: conditions, per-task successes and episodes
with 95% Clopper-Pearson intervals, paired differences with 95% bootstrap intervals, calibration, the audit
against the privileged oracle and the efficiency, the command, config hash and code version, and no absolute
paths. `headline(results_dir)` derives `results/headline.json` from them, and `render_section(results_dir)` the
README section: both read `results/` only, so anyone can check the README against the repository.
"""

from __future__ import annotations

import json
from pathlib import Path

from veritas_core.analysis.stats import rate_with_interval
from veritas_core.analysis.taxonomy import KINDS
from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.steering.condition import Condition

PRIVILEGED = ("oracle_lookahead",)  # verifier names whose conditions read simulator state
RESULT_KEYS = ("successes", "trials", "rate", "ci95_low", "ci95_high")
EXPERIMENT_ORDER = ("verifiers", "n-sweep", "flywheel", "lineage", "horizon-sweep", "rounds", "data-scaling")


def _rates(table: dict) -> dict:
    return {c: {t: {k: r[k] for k in RESULT_KEYS} for t, r in per.items()} for c, per in table.items()}


def _checkpoint_name(path: str | None) -> str | None:
    if not path:
        return None
    p = Path(path)
    return p.parent.name if p.name == "pretrained_model" else p.name


def _is_privileged(batch: dict) -> bool:
    """A condition that reads simulator state: a privileged verifier, or any verifier on the oracle planner."""
    return (
        bool(batch.get("privileged"))
        or batch.get("verifier") in PRIVILEGED
        or (bool(batch.get("condition")) and Condition.parse(batch["condition"]).planner == "oracle")
    )


def summarise_experiment(results: dict) -> dict:
    """The small, path-free summary of one experiment's results.json."""
    conditions = list(results["table"])
    batches = results.get("batches", [])
    privileged = sorted({b["label"] for b in batches if _is_privileged(b)})
    settings = {b["label"]: {"verifier": b.get("verifier"), "n": b.get("n"), "sim_labels": bool(b.get("sim_labels"))}
                for b in batches}  # fmt: skip
    sim_labelled = sorted({b["label"] for b in batches if b.get("sim_labels")})
    calibration = {label: {"matched": c.get("matched"), "all_decisions": c.get("auroc"), "episodes": c["episodes"]}
                   for label, c in (results.get("calibration") or {}).items()}  # fmt: skip
    return {
        "experiment": results["experiment"], "config": results["config_name"], "config_hash": results["config_hash"],
        "code_version": results["code_version"], "command": results["command"], "description": results["description"],
        "checkpoint": _checkpoint_name(results.get("checkpoint")), "planner": results["planner"],
        "episodes_per_task": results["episodes_per_task"], "eval_seed": results["eval_seed"], "sampling_seed": 0,
        "split": results.get("split", "dev"),
        "conditions": conditions, "condition_settings": settings, "privileged": privileged,
        "sim_labels": sim_labelled,
        "table": _rates(results["table"]), "differences": results.get("differences", {}),
        "calibration": calibration, "audit": results.get("audit", {}), "efficiency": results.get("efficiency", {}),
        "failures": results.get("failures", {}),
        **({"ablations": _ablations(results["ablations"])} if results.get("ablations") else {}),
        # finetune-recipes: what each recipe set and its distillation efficiency (its checkpoint by name only)
        **({"recipes": {name: {**r, "checkpoint": _checkpoint_name(r.get("checkpoint"))}
                        for name, r in results["recipes"].items()}} if results.get("recipes") else {}),
    }  # fmt: skip


ABLATION_KEYS = ("decisions", "kendall_tau", "kendall_tau_ci95", "argmax_agreement", "argmax_agreement_random",
                 "stage_deciding_decisions", "stage_pick_rate", "stage_pick_rate_random", "stage_pair_accuracy",
                 "regret")  # fmt: skip


def _ablations(ablations: dict) -> dict:
    """The audit's input ablations without their model paths: per verifier and input set, its replayed metrics."""
    inputs = {label: {k: m.get(k) for k in ABLATION_KEYS} for label, m in ablations["inputs"].items()}
    return {"decisions_of": ablations["decisions_of"], "rule": ablations["rule"], "inputs": inputs}


def summarise_round(summary: dict) -> dict:
    """The small summary of a flywheel round's summary.json."""
    return {
        "experiment": "flywheel", "config": summary["config_name"], "config_hash": summary["config_hash"],
        "code_version": summary["code_version"], "command": summary.get("command") or "veritas flywheel",
        "round": summary["round"], "planner": summary["planner"], "verifier": summary["verifier"], "n": summary["n"],
        "exec_horizon": summary["exec_horizon"], "episodes_per_task": summary["eval_episodes_per_task"],
        "eval_seed": summary["eval_seed"], "sampling_seed": 0, "split": summary.get("split", "dev"),
        "collected": sum(b["trials"] for b in summary["collect"]), "kept": summary["selection"]["episodes"],
        "selection_rule": summary["selection"]["rule"], "checkpoint_in": _checkpoint_name(summary["checkpoint_in"]),
        "checkpoint_out": _checkpoint_name(summary["checkpoint_out"]),
        "table": _rates(summary["eval"]), "differences": summary.get("differences", {}),
        "conditions": list(summary["eval"]), "privileged": [],
    } | _validation(summary)  # fmt: skip


def validation_line(v: dict) -> str:
    """A validated round's verdict (finetune.validation_episodes_per_task), as the round report, the results page
    and the CLI say it."""
    d = v.get("difference") or {}
    paired = (
        f" ({d['mean'] * 100:+.1f} [{d['ci95_low'] * 100:+.1f}, {d['ci95_high'] * 100:+.1f}] points, paired)"
        if d
        else ""
    )
    verdict = "kept" if v["keep"] else "not kept: its parent carries on, and the next round collects with the parent"
    return (f"Validation on {v['trials']} fresh collection layouts (no evaluation layout), unsteered: fine-tuned "
            f"{v['fine_tuned']}, parent {v['parent']} successes{paired}; the fine-tune is {verdict}.")  # fmt: skip


def _validation(summary: dict) -> dict:
    """A validated round's verdict (finetune.validation_episodes_per_task) and the fine-tune it judged."""
    validation = summary.get("validation")
    if not validation:
        return {}
    return {
        "fine_tuned": _checkpoint_name(summary["fine_tuned"]),
        "validation": {k: validation.get(k) for k in ("parent", "fine_tuned", "trials", "keep", "difference")},
    }


def collect(experiments_root: Path, results_dir: Path, config_name: str | None = None) -> list[Path]:
    """Write `results/<experiment>-<config>.json` for the latest output of every experiment found."""
    written = []
    for pointer in sorted(Path(experiments_root).glob("*/latest-*.json")):
        config = pointer.stem.removeprefix("latest-")
        if config_name and config != config_name:
            continue
        where = json.loads(pointer.read_text())
        full = json.loads(Path(where["results"]).read_text())
        name = pointer.parent.name
        # a lineage's summary is already the small one (analysis/lineage_report.py: lineage_summary)
        small = {"flywheel": summarise_round, "lineage": dict}.get(name, summarise_experiment)(full)
        path = Path(results_dir) / f"{name}-{config}.json"
        written.append(atomic_write_bytes(path, (json.dumps(small, indent=1) + "\n").encode()))
    return written


def load(results_dir: Path) -> list[dict]:
    """Every summary under `results/` (not the headline), in the README's order."""
    rank = {name: i for i, name in enumerate(EXPERIMENT_ORDER)}
    out = [json.loads(p.read_text()) for p in sorted(Path(results_dir).glob("*.json")) if p.name != "headline.json"]
    return sorted(out, key=lambda r: (rank.get(r["experiment"], 99), r["config"], r.get("round", 0)))


# --- headline figures --------------------------------------------------------------------------------------------


def _diff(result: dict, label: str, reference: str = "base") -> dict | None:
    return (result["differences"].get(f"{label} - {reference}") or {}).get("overall")


def best_verifier(result: dict) -> str | None:
    """The non-privileged steered condition with the largest overall paired gain over the plain policy."""
    candidates = [c for c in result["conditions"] if c != "base" and c not in result["privileged"] and _diff(result, c)]
    return max(candidates, key=lambda c: _diff(result, c)["mean"], default=None)


# The verifier comparisons the headline reads, by the suffix their figures carry: N = 8 (the targets') and the
# paper's N = 5.
HEADLINE_COMPARISONS = {"n8": "verifiers-paper-n8", "n5": "verifiers-paper-n5"}


# Base-policy profiles (the generalist, the specialist, the pixel generalist) with the N = 8 verifier comparison
# and the rounds of each.
# The specialist is the quickstart/paper base policy: its own comparison (base, VERITAS, the oracle at N = 8 on
# the current code) when run, else the paper profile's N = 8 comparison. The first summary present is read.
PROFILE_COMPARISONS = {"generalist": ("verifiers-generalist",),
                       "specialist": ("verifiers-specialist", "verifiers-paper-n8"),
                       "pixels": ("verifiers-pixels",), "diffusion": ("verifiers-diffusion",)}  # fmt: skip
OWN_BEST_PROFILES = ("pixels", "diffusion")  # steering_gain.best.n8.P from the profile's own comparison
PROFILE_ROUNDS = {"generalist": ("rounds-generalist",), "specialist": ("rounds-specialist", "rounds-paper"),
                  "pixels": ("rounds-pixels",)}  # fmt: skip


# The final comparisons, run once on the test split (evaluate.split: test), by the suffix their figures carry:
# they take the plain names (steering_gain.best.n8, ...) and the development figures of the same names move to
# NAME.dev. Each figure says its split.
TEST_COMPARISONS = {"n8": "verifiers-specialist-test", "n8.generalist": "verifiers-generalist-test",
                    "n8.pixels": "verifiers-pixels-test"}  # fmt: skip
TEST_SWEEPS = {"": "n-sweep-specialist-test", ".generalist": "n-sweep-generalist-test"}
# rounds whose collector is the best non-privileged verifier (flywheel with it as verifier.name; the generalist's
# was run as `--set name=generalist-rounds-student`, the counterfactual student collecting)
BEST_ROUNDS = {"best.generalist": ("rounds-generalist-best", "rounds-generalist-rounds-student"),
               "best.specialist": ("rounds-specialist-best",), "best.pixels": ("rounds-pixels-best",)}  # fmt: skip
# the chosen fine-tuning recipe (recipe `config`: the profile's own finetune section) on round 1's collection,
# reported once on the test split: finetune_gain.round1.P.test and distillation_efficiency.round1.P
TEST_RECIPES = {"specialist": "finetune-recipes-quickstart-test",
                "generalist": "finetune-recipes-generalist-recipes-test",
                "pixels": "finetune-recipes-pixels-showcase-test"}  # fmt: skip
# long lineages (`veritas flywheel --until K`): base_success.P.roundK of the last round and
# steering_gain.roundk_vs_round1.steered.P (round 3 and the last), whether the wheel compounds
# (the generalist's: its profile's lineage run once on the test split, `--set evaluate.split=test`, else the
# development lineage of the form it had until 2026-12-24)
# (generalist_large: configs/generalist-large.yaml's development lineage, the student collecting; pixels_large:
# configs/pixels-large.yaml's, VERITAS informative collecting, the pixel showcase's form at 4x the MLP;
# pixels_large_frombase: configs/pixels-large-frombase.yaml's, the same base and collector in the generalist's form)
LINEAGES = {"generalist": ("lineage-generalist-lineage-test", "lineage-generalist-student"),
            "pixels": ("lineage-pixels-showcase",),
            "generalist_large": ("lineage-generalist-large-student",),
            "pixels_large": ("lineage-pixels-large",),
            "pixels_large_frombase": ("lineage-pixels-large-frombase",)}  # fmt: skip
# a development lineage's round-K policy measured once against the base on the test split, where running the whole
# lineage again on test layouts would cost its rounds again: both checkpoints evaluated unsteered on the test
# layouts (`veritas eval --plain --set evaluate.split=test`), paired by `veritas experiment compare-checkpoints
# --split test` (b the round's checkpoint, a the base): finetune_gain.roundK.P.test (a test-split lineage's own
# figure of the same name, read first, wins)
TEST_CHECKPOINT_GAINS = {"round3.pixels": "audit/compare-pixels-round3-generalist-form-vs-base-test",
                         "round3.generalist_large": "audit/compare-generalist-large-round3-vs-base-test",
                         "round1.pixels_large": "audit/compare-pixels-large-round1-vs-base-test",
                         "round1.pixels_large_frombase":
                             "audit/compare-pixels-large-frombase-round1-vs-base-test",
                         "round2.pixels_large_frombase":
                             "audit/compare-pixels-large-frombase-round2-vs-base-test"}  # fmt: skip
# lineages collected by a learned verifier retrained every round: efficiency.learned.roundK (K = 1, 3) from the
# audit of round K's collection (`veritas flywheel -c configs/quickstart.yaml --until 3`: the counterfactual student)
# (the generalist's first: 200 collection episodes a round against the quickstart's 40)
LEARNED_LINEAGES = ("lineage-generalist-student", "lineage-quickstart")
# the two learned routes on the same inputs: simulator labels (counterfactual) and own-log labels (foresight)
ROUTES = {"student": "counterfactual", "foresight": "foresight"}


def headline(results_dir: Path, comparisons: dict[str, str] = HEADLINE_COMPARISONS,
             profiles: dict[str, tuple[str, ...]] = PROFILE_COMPARISONS,
             rounds: dict[str, tuple[str, ...]] = PROFILE_ROUNDS,
             lineages: dict[str, tuple[str, ...]] = LINEAGES) -> list[dict]:  # fmt: skip
    """Every headline figure, each with its `split` (dev or test); see `_headline`. A test-split figure takes its
    plain name, and a development figure of the same name is kept as NAME.dev."""
    # one figure per name and split, the first source's: round 1 of a test-split lineage is the chosen recipe's
    # round 1 again, whose distillation_efficiency.round1.P the recipe experiment (read first) already gives
    figures, seen = [], set()
    for f in _headline(results_dir, comparisons, profiles, rounds, lineages):
        if (f["figure"], f["split"]) not in seen:
            seen.add((f["figure"], f["split"]))
            figures.append(f)
    tested = {f["figure"] for f in figures if f["split"] == "test"}
    for f in figures:
        if f["split"] != "test" and f["figure"] in tested:
            f["figure"] += ".dev"
    return figures


def _split_of(summary: dict, figures: list[dict]) -> list[dict]:
    return [f | {"split": summary.get("split", "dev")} for f in figures]


def _headline(results_dir: Path, comparisons: dict[str, str], profiles: dict[str, tuple[str, ...]],
              rounds: dict[str, tuple[str, ...]], lineages: dict[str, tuple[str, ...]]) -> list[dict]:  # fmt: skip
    """The headline figures (fractions) from the verifier comparisons `results/<name>.json`: the plain policy's
    success (from the first comparison present), then per comparison the gains of veritas, of every privileged
    reference and of the best non-privileged verifier (its name in "verifier"), its efficiency, Kendall tau with
    the oracle and length-matched AUROC; then per base-policy profile P its `base_success.P`,
    `wrong_object_share.P` (of the base's failures) and `steering_gain.veritas.n8.P`; then from each profile's
    rounds experiment its fine-tuning gains and distillation gap (`_rounds_figures`)."""
    figures: list[dict] = []
    for suffix, comparison in comparisons.items():
        if r := _first_summary(results_dir, (comparison,)):
            figures += _split_of(r, _comparison_figures(r, suffix, with_base=not figures))
    for profile, candidates in profiles.items():
        if summary := _first_summary(results_dir, candidates):
            figures += _split_of(summary, _profile_figures(summary, profile))
    for profile, candidates in rounds.items():
        if summary := _first_summary(results_dir, candidates):
            figures += _split_of(summary, _rounds_figures(summary, profile))
    for suffix, comparison in TEST_COMPARISONS.items():
        if r := _first_summary(results_dir, (comparison,)):
            figures += _split_of(r, _comparison_figures(r, suffix, with_base=False) + _route_figures(r, suffix))
    for suffix, sweep in TEST_SWEEPS.items():
        if r := _first_summary(results_dir, (sweep,)):
            figures += _split_of(r, _sweep_figures(r, suffix))
    for profile, candidates in BEST_ROUNDS.items():
        if summary := _first_summary(results_dir, candidates):
            figures += _split_of(summary, _rounds_figures(summary, profile))
    for profile, name in TEST_RECIPES.items():
        if summary := _first_summary(results_dir, (name,)):
            figures += _split_of(summary, _recipe_figures(summary, profile))
    for profile, candidates in lineages.items():
        if summary := _first_summary(results_dir, candidates):
            figures += _split_of(summary, _lineage_figures(summary, profile))
    for figure, name in TEST_CHECKPOINT_GAINS.items():
        if (summary := _first_summary(results_dir, (name,))) and summary.get("split") == "test":
            figures += _split_of(summary, [_checkpoint_gain_figure(summary, f"finetune_gain.{figure}.test")])
    if summary := _first_summary(results_dir, LEARNED_LINEAGES):
        figures += _learned_lineage_figures(summary)
    return figures


def _checkpoint_gain_figure(r: dict, name: str) -> dict:
    """A compare-checkpoints summary's overall paired difference, b - a, as the figure `name`."""
    d = r["difference"]["overall"]
    return _figure(name, d["mean"], d["ci95_low"], d["ci95_high"], d["pairs"], r["command"], checkpoint=r["b"],
                   base=r["a"])  # fmt: skip


def _learned_lineage_figures(r: dict) -> list[dict]:
    """`efficiency.learned.roundK` (K = 1, 3): the share of the privileged lookahead's headroom over a random pick
    that the collecting learned verifier's choices took, on round K's audited collection. Those are the round's own
    fresh collection layouts, decisions the verifier was not trained on (it is retrained before the round
    collects): not the test split (so `split` is dev), and the figure says which layouts it was measured on."""
    figures = []
    for row in r["rounds"]:
        if row["round"] in (1, 3) and row.get("verifier_efficiency") is not None:
            figures.append(_figure(f"efficiency.learned.round{row['round']}", row["verifier_efficiency"], None,
                                   None, row.get("collected"), r["command"], verifier=row.get("verifier"),
                                   kendall_tau=row.get("verifier_tau"), split="dev",
                                   measured_on=f"round {row['round']}'s collection layouts"))  # fmt: skip
    return figures


def _lineage_figures(r: dict, profile: str) -> list[dict]:
    """`base_success.P.roundK`: the last round's policy unsteered; `steering_gain.roundk_vs_round1.steered.P`:
    round k's policy steered minus round 1's steered, paired (k = 3 and the last round);
    `distillation_efficiency.round1.P`: round 1's (a point estimate, as the rows give it); on a test-split
    lineage, `finetune_gain.round3.P.test`: round 3's policy unsteered minus the base, paired."""
    last = r["rounds"][-1] if r["rounds"] else None
    if not last or not last["round"] or not last.get("unsteered"):
        return []
    u = last["unsteered"]
    figures = [_figure(f"base_success.{profile}.round{last['round']}", u["rate"], u["ci95_low"], u["ci95_high"],
                       u.get("trials"), r["command"], checkpoint=last["checkpoint"])]  # fmt: skip
    first = next((row for row in r["rounds"] if row["round"] == 1), None)
    if first and first.get("distillation_efficiency") is not None and first.get("gain"):
        figures.append(_figure(f"distillation_efficiency.round1.{profile}", first["distillation_efficiency"], None,
                               None, first["gain"]["pairs"], r["command"]))  # fmt: skip
    # round 3's policy unsteered against the base, on the split run once
    if r.get("split") == "test" and (d := (r.get("vs_base") or {}).get("3")):
        figures.append(_figure(f"finetune_gain.round3.{profile}.test", d["mean"], d["ci95_low"], d["ci95_high"],
                               d["pairs"], r["command"]))  # fmt: skip
    for k in sorted({3, last["round"]}):
        if d := (r.get("steered_vs_round1") or {}).get(str(k)):
            figures.append(_figure(f"steering_gain.round{k}_vs_round1.steered.{profile}", d["mean"], d["ci95_low"],
                                   d["ci95_high"], d["pairs"], r["command"]))  # fmt: skip
    return figures


def _recipe_figures(r: dict, profile: str) -> list[dict]:
    """`finetune_gain.round1.P.test` (the chosen recipe's policy unsteered minus the base, paired) and
    `distillation_efficiency.round1.P`: (fine-tuned - base) / (steered - base), a point estimate, null with the
    reason when steering found nothing to distil (steered not above base)."""
    recipe = (r.get("recipes") or {}).get("config")
    gain = (r["differences"].get("recipe config - base") or {}).get("overall")
    steered = (r["differences"].get("steered - base") or {}).get("overall")
    if not recipe or not gain:
        return []
    figures = [_figure(f"finetune_gain.round1.{profile}.test", gain["mean"], gain["ci95_low"], gain["ci95_high"],
                       gain["pairs"], r["command"], checkpoint=recipe.get("checkpoint"))]  # fmt: skip
    efficiency = recipe.get("distillation_efficiency")
    why = None if efficiency is not None else (
        f"steered - base is {steered['mean']:+.3f} [{steered['ci95_low']:+.3f}, {steered['ci95_high']:+.3f}]: "
        "nothing above the base to distil" if steered else "no steered condition")  # fmt: skip
    figures.append(_figure(f"distillation_efficiency.round1.{profile}", efficiency, None, None, gain["pairs"],
                           r["command"], **({"undefined_because": why} if why else {})))  # fmt: skip
    return figures


def _route_figures(r: dict, suffix: str) -> list[dict]:
    """`steering_gain.student.SUFFIX` and `steering_gain.foresight.SUFFIX`: the learned verifier on simulator
    labels and the one on its own logs, the same inputs, in one comparison."""
    figures = []
    for route, label in ROUTES.items():
        if d := _diff(r, label):
            figures.append(_figure(f"steering_gain.{route}.{suffix}", d["mean"], d["ci95_low"], d["ci95_high"],
                                   d["pairs"], r["command"], verifier=label))  # fmt: skip
    return figures


def _sweep_figures(r: dict, suffix: str) -> list[dict]:
    """`steering_gain.best.nN` (N > 1) of an N sweep of the best verifier (`steered:n=N` against the plain
    policy); the N = 8 figure comes from the comparison, not from here."""
    figures = []
    for c in r["conditions"]:
        n = (r.get("condition_settings", {}).get(c) or {}).get("n")
        if c != "base" and n in (16, 32) and (d := _diff(r, c)):
            figures.append(_figure(f"steering_gain.best.n{n}{suffix}", d["mean"], d["ci95_low"], d["ci95_high"],
                                   d["pairs"], r["command"], verifier=(r.get("condition_settings", {}).get(c) or {})
                                   .get("verifier")))  # fmt: skip
    return figures


def _first_summary(results_dir: Path, names: tuple[str, ...]) -> dict | None:
    """The first of `results/<name>.json` that exists, read."""
    path = next((p for n in names if (p := Path(results_dir) / f"{n}.json").is_file()), None)
    return json.loads(path.read_text()) if path else None


def _rounds_figures(r: dict, profile: str) -> list[dict]:
    """`finetune_gain.round1.P` and `.round3.P` (round k's fine-tuned policy unsteered, paired against round 1's
    base) and `distillation_gap.P` (the last round's unsteered policy minus round 1's steered one)."""
    figures, reference = [], r["conditions"][0]
    rounds = sorted({int(c.split(":")[0].split()[1]) for c in r["conditions"] if c.startswith("round ")})
    for k in sorted({1, rounds[-1]}) if rounds else ():
        d = _diff(r, f"round {k}: fine-tuned", reference)
        if d:
            figures.append(_figure(f"finetune_gain.round{k}.{profile}", d["mean"], d["ci95_low"], d["ci95_high"],
                                   d["pairs"], r["command"]))  # fmt: skip
    # distillation compares a later round's policy with round 1's steering: nothing to say after one round
    d = _diff(r, f"round {rounds[-1]}: fine-tuned", "round 1: steered") if rounds and rounds[-1] > 1 else None
    if d:
        figures.append(_figure(f"distillation_gap.{profile}", d["mean"], d["ci95_low"], d["ci95_high"], d["pairs"],
                               r["command"]))  # fmt: skip
    return figures


def _figure(name: str, value, low, high, episodes, command: str, **extra) -> dict:
    """One headline entry (the format results/headline.json documents)."""
    return {"figure": name, "value": value, "ci_low": low, "ci_high": high, "episodes": episodes, "command": command,
            **extra}  # fmt: skip


def _profile_figures(r: dict, profile: str) -> list[dict]:
    base = r["table"]["base"]["overall"]
    tasks = sorted(t for t in r["table"]["base"] if t != "overall")  # a one-task profile (diffusion) says so
    figures = [_figure(f"base_success.{profile}", base["rate"], base["ci95_low"], base["ci95_high"], base["trials"],
                       r["command"], tasks=tasks)]  # fmt: skip
    kinds = (r.get("failures", {}).get("base") or {}).get("overall")
    failures = sum(v for k, v in kinds.items() if k != "success") if kinds else 0
    if failures:
        share = rate_with_interval(kinds["wrong_object"], failures)  # Clopper-Pearson over the failures
        figures.append(_figure(f"wrong_object_share.{profile}", share["rate"], share["ci95_low"], share["ci95_high"],
                               failures, r["command"], unit="failed base episodes"))  # fmt: skip
    d = _diff(r, "veritas")
    if d:
        figures.append(_figure(f"steering_gain.veritas.n8.{profile}", d["mean"], d["ci95_low"], d["ci95_high"],
                               d["pairs"], r["command"]))  # fmt: skip
    # the generalist's and specialist's best verifiers are the test split's comparisons (TEST_COMPARISONS): a
    # development comparison of VERITAS alone would name VERITAS "best" beside them
    if profile in OWN_BEST_PROFILES and (best := best_verifier(r)) and (d := _diff(r, best)):
        figures.append(_figure(f"steering_gain.best.n8.{profile}", d["mean"], d["ci95_low"], d["ci95_high"],
                               d["pairs"], r["command"], verifier=best))  # fmt: skip
    return figures


def _comparison_figures(r: dict, suffix: str, *, with_base: bool) -> list[dict]:
    command, figures = r["command"], []

    def add(name: str, value, low=None, high=None, episodes=None, **extra) -> None:
        if value is not None:
            figures.append(_figure(name, value, low, high, episodes, command, **extra))

    if with_base:
        base = r["table"]["base"]["overall"]
        add("base_success", base["rate"], base["ci95_low"], base["ci95_high"], base["trials"])
    for label in ("veritas", *r["privileged"]):
        d = _diff(r, label)
        if d:
            add(f"steering_gain.{label}.{suffix}", d["mean"], d["ci95_low"], d["ci95_high"], d["pairs"])
    best = best_verifier(r)
    if best:
        d = _diff(r, best)
        add(f"steering_gain.best.{suffix}", d["mean"], d["ci95_low"], d["ci95_high"], d["pairs"], verifier=best)
        e = (r.get("efficiency", {}).get(best) or {}).get("overall")
        if e:
            add(f"efficiency.best.{suffix}", e["efficiency"], e["ci95_low"], e["ci95_high"], e["triples"],
                verifier=best)  # fmt: skip
        a = (r.get("audit", {}).get(best) or {}).get("overall")
        if a and a.get("kendall_tau") is not None:
            low, high = a.get("kendall_tau_ci95") or (None, None)
            add(f"kendall_tau.best.{suffix}", a["kendall_tau"], low, high, a["decisions"], verifier=best,
                unit="decisions")  # fmt: skip
        c = (r.get("calibration", {}).get(best) or {}).get("matched") or {}
        if c.get("auroc"):
            add(f"auroc.best.{suffix}", c["auroc"]["auroc"], c["auroc"]["ci95_low"], c["auroc"]["ci95_high"],
                c["auroc"]["episodes"], verifier=best, decisions=c["decisions"])  # fmt: skip
    return figures


def write_headline(results_dir: Path) -> Path:
    figures = headline(results_dir)
    return atomic_write_bytes(Path(results_dir) / "headline.json", (json.dumps(figures, indent=1) + "\n").encode())


# --- the README section --------------------------------------------------------------------------------------------


def _num(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def fmt_rate(r: dict) -> str:
    return f"{r['rate']:.2f} [{r['ci95_low']:.2f}, {r['ci95_high']:.2f}] ({r['successes']}/{r['trials']})"


def fmt_diff(d: dict | None) -> str:
    return f"{d['mean']:+.2f} [{d['ci95_low']:+.2f}, {d['ci95_high']:+.2f}]" if d else "-"


def _label(result: dict, c: str) -> str:
    """A condition as tables name it: privileged references (simulator state at run time) and verifiers trained
    on simulator labels (none at run time) say so."""
    if c in result["privileged"]:
        return f"{c} (privileged)"
    return f"{c} (sim labels)" if c in result.get("sim_labels", ()) else c


def _table(result: dict) -> list[str]:
    conditions, table = result["conditions"], result["table"]
    tasks = list(table[conditions[0]])
    lines = ["| task | " + " | ".join(_label(result, c) for c in conditions) + " |",
             "|---" * (len(conditions) + 1) + "|"]  # fmt: skip
    for t in tasks:
        lines.append(f"| {t} | " + " | ".join(fmt_rate(table[c][t]) if t in table[c] else "-" for c in conditions)
                     + " |")  # fmt: skip
    if result["differences"]:
        names = list(result["differences"])
        lines += ["", "Paired differences (same layouts and sampling seeds), 95% bootstrap intervals:", "",
                  "| task | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]  # fmt: skip
        for t in tasks:
            lines.append(f"| {t} | " + " | ".join(fmt_diff(result["differences"][n].get(t)) for n in names) + " |")
    return lines


def _audit_table(result: dict) -> list[str]:
    audit, efficiency = result.get("audit") or {}, result.get("efficiency") or {}
    if not audit:
        return []
    lines = ["", "Audit against the privileged lookahead (the same candidates, every decision; random choice in "
             "brackets) and the share of the oracle's gain each verifier gets (efficiency, paired, 95% bootstrap):",
             "", "| verifier | Kendall tau | argmax = oracle's | best stage at stage-deciding decisions | tied "
             "decisions | trace complete among failures | efficiency |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, per_task in audit.items():
        a = per_task["overall"]
        e = (efficiency.get(label) or {}).get("overall")
        eff = f"{e['efficiency']:+.2f} [{e['ci95_low']:+.2f}, {e['ci95_high']:+.2f}]" if e else "-"

        complete = a.get("trace_complete_among_failures")
        lines.append(f"| {_label(result, label)} | {_num(a['kendall_tau'])} | {_num(a['argmax_agreement'])} "
                     f"({_num(a['argmax_agreement_random'])}) | {_num(a['stage_pick_rate'])} "
                     f"({_num(a['stage_pick_rate_random'])}, {a['stage_deciding_decisions']} decisions) | "
                     f"{_num(a['tied_decisions'])} | {_num(complete)} | {eff} |")  # fmt: skip
    return lines


def _ablation_table(result: dict) -> list[str]:
    """The audit's input ablations: each verifier replayed on the same audited decisions."""
    ablations = result.get("ablations")
    if not ablations:
        return []

    lines = ["", f"Input ablations, replayed offline on the {ablations['decisions_of']} condition's audited decisions "
             f"(every verifier the same decisions, rule {ablations['rule']}; random choice in brackets):", "",
             "| verifier (inputs) | Kendall tau | argmax = oracle's | best stage at stage-deciding decisions | "
             "stage pairs ordered right | regret |", "|---|---|---|---|---|---|"]  # fmt: skip
    for label, a in ablations["inputs"].items():
        lines.append(f"| {label} | {_num(a['kendall_tau'])} | {_num(a['argmax_agreement'])} "
                     f"({_num(a['argmax_agreement_random'])}) | {_num(a['stage_pick_rate'])} "
                     f"({_num(a['stage_pick_rate_random'])}, {a['stage_deciding_decisions']} decisions) | "
                     f"{_num(a['stage_pair_accuracy'])} | {_num(a['regret'], 3)} |")  # fmt: skip
    return lines


def _failure_table(result: dict) -> list[str]:
    """Episodes by how they ended, per condition, over all tasks (veritas_core/analysis/taxonomy.py)."""
    failures = result.get("failures") or {}
    if not failures:
        return []
    lines = ["", "How episodes ended, all tasks (veritas_core/analysis/taxonomy.py):", "",
             "| condition | " + " | ".join(k.replace("_", " ") for k in KINDS) + " |",
             "|---" * (len(KINDS) + 1) + "|"]  # fmt: skip
    for label, per_task in failures.items():
        row = per_task.get("overall", {})
        lines.append(f"| {_label(result, label)} | " + " | ".join(str(row.get(k, 0)) for k in KINDS) + " |")
    return lines


def _calibration_lines(result: dict) -> list[str]:
    lines = []
    for label, c in (result.get("calibration") or {}).items():
        matched, every = c.get("matched") or {}, c.get("all_decisions")
        if matched.get("auroc"):
            a = matched["auroc"]
            lines.append(f"- calibration, {label}: AUROC {a['auroc']:.2f} [{a['ci95_low']:.2f}, {a['ci95_high']:.2f}] "
                         f"over the first {matched['decisions']} decisions (length-matched)"
                         + (f", {every['auroc']:.2f} over all decisions" if every else "")
                         + f"; {c['episodes']} episodes")  # fmt: skip
    return ["", *lines] if lines else []


def _lineage_section(r: dict) -> list[str]:
    """A lineage's rounds: each policy's success, against the base (unsteered) and round 1 (steered), paired."""

    def rate(x: dict | None) -> str:
        return f"{x['rate']:.3f} [{x['ci95_low']:.2f}, {x['ci95_high']:.2f}]" if x else "-"

    lines = [f"### lineage {r['config']}", "",
             f"Round 0 is the base; round k fine-tuned round k-1's policy on its verified successes. "
             f"{r['episodes_per_task']} evaluation layouts per task ({r['split']} split), the same in every round; "
             "differences paired on layout and sampling seed.", "",
             "| round | checkpoint | unsteered | steered | unsteered - base | steered - round 1 steered | "
             "gain over parent | kept / collected | distillation efficiency |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for row in r["rounds"]:
        k = str(row["round"])
        made = f"{row['kept']} / {row['collected']}" if "kept" in row else "-"
        lines.append(f"| {k} | `{row['checkpoint']}` | {rate(row.get('unsteered'))} | {rate(row.get('steered'))} | "
                     f"{fmt_diff((r.get('vs_base') or {}).get(k))} | "
                     f"{fmt_diff((r.get('steered_vs_round1') or {}).get(k))} | {fmt_diff(row.get('gain'))} | "
                     f"{made} | {_num(row.get('distillation_efficiency'))} |")  # fmt: skip
    made_by = f"Command: `{r['command']}` (config hash `{r['config_hash']}`, code `{r['code_version']}`)."
    return [*lines, "", made_by, ""]


def render_section(results_dir: Path) -> str:
    """The README's results section, from `results/*.json` only."""
    results = load(results_dir)
    lines = ["Generated by `veritas experiment results` from `results/*.json` (the summaries of the latest runs, "
             "committed); each block names the command that produced it. Success is the simulator's at the final "
             "step; rates carry 95% Clopper-Pearson intervals, differences paired 95% bootstrap intervals; "
             "sampling seed 0. Conditions marked (privileged) read simulator state: references, never defaults; "
             "(sim labels): learned from the simulator's labels, reading no simulator state when they score.",
             ""]  # fmt: skip
    for r in results:
        if r["experiment"] == "lineage":
            lines += _lineage_section(r)
            continue
        if r["experiment"] == "flywheel":
            lines += [f"### flywheel round {r['round']} ({r['config']})", "",
                      f"Collection: {r['collected']} steered episodes ({r['verifier']}, N = {r['n']}) -> {r['kept']} "
                      f"kept ({r['selection_rule']}). Evaluation: {r['episodes_per_task']} layouts per task. "
                      f"Planner: {r['planner']}. Checkpoints `{r['checkpoint_in']}` -> `{r['checkpoint_out']}`."
                      + (f" {validation_line(r['validation'])} (fine-tune `{r['fine_tuned']}`)" if r.get("validation")
                         else ""), ""]  # fmt: skip
        else:
            lines += [f"### {r['experiment']} ({r['config']})", "", r["description"],
                      f"{r['episodes_per_task']} evaluation layouts per task ({r.get('split', 'dev')} split), "
                      f"checkpoint `{r['checkpoint']}`; planner: {r['planner']}.", ""]  # fmt: skip
        lines += _table(r) + _audit_table(r) + _ablation_table(r) + _failure_table(r) + _calibration_lines(r)
        lines += ["", f"Command: `{r['command']}` (config hash `{r['config_hash']}`, code `{r['code_version']}`).", ""]
    if not results:
        lines.append("No results yet: run `veritas experiment run NAME -c CONFIG`, then `veritas experiment results`.")
    return "\n".join(lines).rstrip() + "\n"


def plot_overall(results_dir: Path, out: Path, conditions: tuple[str, ...] = ("base", "veritas", "foresight",
                 "oracle_lookahead")) -> Path | None:  # fmt: skip
    """The README's picture: overall success with 95% intervals per profile's verifier comparison
    (results/verifiers-*.json), the privileged reference hatched. None when results/ holds no comparison."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = sorted(Path(results_dir).glob("verifiers-*.json"))
    if not files:
        return None
    summaries = [json.loads(f.read_text()) for f in files]
    fig, ax = plt.subplots(figsize=(max(7.5, 1.9 * len(summaries)), 3.2))  # room for each checkpoint's name
    width = 0.8 / len(conditions)
    for j, condition in enumerate(conditions):
        xs, rates, errors = [], [], [[], []]
        for i, s in enumerate(summaries):
            rate = s["table"].get(condition, {}).get("overall")
            if rate is None:
                continue
            xs.append(i + (j - (len(conditions) - 1) / 2) * width)
            rates.append(rate["rate"])
            errors[0].append(rate["rate"] - rate["ci95_low"])
            errors[1].append(rate["ci95_high"] - rate["rate"])
        privileged = condition in PRIVILEGED
        ax.bar(xs, rates, width, yerr=errors, capsize=2, label=condition + (" (privileged)" if privileged else ""),
               hatch="//" if privileged else None, edgecolor="black", linewidth=0.5)  # fmt: skip
    # "pretrain-<id>" on two lines: one line of config and checkpoint per group overlapped its neighbours
    names = [f"{s['config']}\n" + (s["checkpoint"] or "").replace("-", "\n", 1) for s in summaries]
    ax.set_xticks(range(len(summaries)), names, fontsize=7)
    ax.set_ylabel("success, all 4 tasks")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    ax.set_title("Best-of-N steering: overall success with 95% intervals (results/verifiers-*.json)", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
