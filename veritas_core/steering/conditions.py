"""The condition language: which episodes a batch runs (`batch_specs`) and how a condition name such as "base",
"steered", "veritas:n=16" or "steered:h=2" becomes the settings of a batch (`steer_settings`)."""

from __future__ import annotations

from dataclasses import replace

from veritas_core.config import ExperimentConfig

PURPOSES = ("collect", "eval")


def batch_specs(config: ExperimentConfig, task: str, purpose: str, round_k: int, repeat: int = 0):
    """The episodes of a batch. `repeat` k runs the same layouts with the k-th set of sampling seeds."""
    from veritas_core.steering.specs import collection_episodes, evaluation_episodes, test_split_episodes

    if purpose == "collect":  # new random layouts every round (round k starts at seed + 10,000 k)
        return collection_episodes(task, config.rollout.episodes_per_task, config.rollout.seed + 10_000 * round_k,
                                   repeat)  # fmt: skip
    if purpose == "eval":  # the same layouts and sampling seeds for every checkpoint: paired comparisons
        if config.evaluate.split == "test":
            return test_split_episodes(task, config.evaluate.episodes_per_task, repeat)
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
    from veritas_core.steering.batch import SteerSettings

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
