"""Which episodes a batch runs (`batch_specs`) and how a condition (steering/condition.py: "base", "steered",
"veritas:n=16", "steered:h=2", ...) becomes the settings of a batch (`steer_settings`)."""

from __future__ import annotations

from dataclasses import replace

from veritas_core import verifiers  # noqa: F401 - registers the built-in verifiers
from veritas_core.config import ExperimentConfig
from veritas_core.steering.batch import SteerSettings
from veritas_core.steering.condition import Condition, ConditionError
from veritas_core.steering.specs import collection_episodes, evaluation_episodes, test_split_episodes
from veritas_core.verifiers.base import VERIFIER_REGISTRY

PURPOSES = ("collect", "validate", "eval")
# A round's validation layouts: collection layouts of its own seed range (round k's collection uses seed + 10,000 k
# onwards, at most 1,000 of them per task), past anything it collects on.
VALIDATION_OFFSET = 5_000


def batch_specs(config: ExperimentConfig, task: str, purpose: str, round_k: int, repeat: int = 0):
    """The episodes of a batch. `repeat` k runs the same layouts with the k-th set of sampling seeds."""
    if purpose == "collect":  # new random layouts every round (round k starts at seed + 10,000 k)
        return collection_episodes(task, config.rollout.episodes_per_task, config.rollout.seed + 10_000 * round_k,
                                   repeat)  # fmt: skip
    if purpose == "validate":  # fresh collection layouts of the round, the same for parent and fine-tune: paired
        first = config.rollout.seed + 10_000 * round_k + VALIDATION_OFFSET
        return collection_episodes(task, config.finetune.validation_episodes_per_task, first, repeat)
    if purpose == "eval":  # the same layouts and sampling seeds for every checkpoint: paired comparisons
        if config.evaluate.split == "test":
            return test_split_episodes(task, config.evaluate.episodes_per_task, repeat)
        return evaluation_episodes(task, config.evaluate.episodes_per_task, config.evaluate.seed, repeat)
    raise ValueError(f"unknown purpose {purpose!r}; purposes: {', '.join(PURPOSES)}")


def steer_settings(config: ExperimentConfig, checkpoint: str, condition: str | Condition, mcap_dir: str | None,
                   meta: dict):  # fmt: skip
    """How a condition runs: "base" = the plain policy (one sample, no plan, executed as drawn; "base:h=H" at
    execution horizon H, the unsteered control of a horizon sweep); "steered" = the config's verifier, N and
    horizon; "NAME[:k=v,...]" = verifier NAME (its parameters from the config when it is the config's verifier,
    then k=v), with n=N and h=H overriding N and the horizon (e.g. "random:n=8", "veritas:n=16", "steered:h=2"),
    audit=true logging the lookahead's potentials and planner=KIND another planner."""
    condition = Condition.parse(condition)
    settings = SteerSettings.from_config(config, checkpoint, mcap_dir, meta)
    if condition.is_plain:
        settings = replace(settings, n=1, verifier="first_sample", verifier_params={}, audit=False)
    if condition.audit is not None:
        settings = replace(settings, audit=condition.audit)
    if condition.planner is not None:  # e.g. "veritas:planner=oracle": the same verifier on the privileged trace
        settings = replace(settings, planner={**settings.planner, "kind": condition.planner})
    params = condition.verifier_params
    if condition.name not in ("steered", "base"):
        if condition.name not in VERIFIER_REGISTRY:
            raise ConditionError(f"condition {str(condition)!r}: unknown verifier {condition.name!r}; "
                                 f"registered: {', '.join(sorted(VERIFIER_REGISTRY))}")  # fmt: skip
        base_params = settings.verifier_params if condition.name == settings.verifier else {}
        settings = replace(settings, verifier=condition.name, verifier_params={**base_params, **params})
    elif params:
        settings = replace(settings, verifier_params={**settings.verifier_params, **params})
    n = condition.n if condition.n is not None else settings.n
    h = condition.h if condition.h is not None else settings.exec_horizon
    if not 1 <= h <= config.generator.chunk_length:
        raise ConditionError(f"condition {str(condition)!r}: h must be in 1..{config.generator.chunk_length}")
    return replace(settings, n=n, exec_horizon=h)


def refuse_privileged_collection(config: ExperimentConfig, settings, purpose: str, condition) -> None:
    """A privileged reference (simulator state) never collects training data unless the config allows it."""
    if purpose == "collect" and settings.privileged and not config.flywheel.allow_privileged:
        raise ValueError(f"condition {condition!r} reads simulator state (verifier {settings.verifier!r}, planner "
                         f"{settings.planner.get('kind')!r}): a privileged reference never selects training data "
                         "unless flywheel.allow_privileged is true")  # fmt: skip
