"""The declared behaviour versions hold (veritas_core/code_versions.py): rollouts, selections, exports, fine-tunes and
learned verifiers are keyed on declared versions, not on source text, and these tests keep the versions honest.
Tiny real runs of each step are fingerprinted and compared with behaviour_fingerprints.json at the current versions:

- a change that alters what a step computes fails here until its version moves (and the fingerprint is re-recorded:
  tests/fingerprints.py),
- a change that alters nothing (a refactor, a moved import, a comment) passes and re-keys no cached result.

Each rollout fingerprint is one batch steered by one verifier, so a change to one verifier's scores names it."""

from __future__ import annotations

from pathlib import Path

import fingerprints
import numpy as np
import pytest

from veritas_core import code_versions

FINGERPRINTS = Path(__file__).with_name("behaviour_fingerprints.json")
# a fine-tune's first Adam steps: see test_recipes.MAY_MOVE
MAY_MOVE = 0.1
# the verifiers that steer without a trained model: batch name -> (verifier, the parameters it steers by here)
PLAIN = {"first_sample": ("first_sample", {}), "random": ("random", {"seed": 3}), "heuristic": ("heuristic", {}),
         "veritas": ("veritas", {}), "veritas-informative": ("veritas", {"preset": "informative"}),
         "vlm_constraints": ("vlm_constraints", {}), "oracle_lookahead": ("oracle_lookahead", {})}  # fmt: skip
LEARNED = ("counterfactual", "foresight", "vgps", "robomonkey")
# Tensors a model's loss leaves undetermined, kept out of its fingerprint. The counterfactual student's ranking loss
# is unchanged by adding a constant to one decision's scores, so its output biases get no gradient but rounding
# noise, which Adam scales into whole steps, and its hidden biases nearly none where a unit is on for every
# candidate of a decision: on an AMD EPYC box they came out up to 18% apart from an Intel one's, every weight
# matrix within 1e-5. The weights still fingerprint its training.
UNDETERMINED = {"counterfactual": ".bias"}


def batch_fingerprint(store, episode_ids: list[str]) -> dict[str, float]:
    """What a batch did: its successes and lengths, and projections of every executed action, every candidate's
    score, the choices and the audit's potentials."""
    episodes = [r for r in store.episodes(frames=False).to_pylist() if r["episode_id"] in set(episode_ids)]
    steps = sorted(store.steps(episode_ids, columns=["episode_id", "t", "action", "chosen", "scores", "oracle"])
                   .to_pylist(), key=lambda r: (r["episode_id"], r["t"]))  # fmt: skip
    out = {"successes": float(sum(r["success"] for r in episodes)), "frames": float(sum(r["length"] for r in episodes))}
    for column in ("action", "scores", "oracle"):
        values = [v for r in steps if r[column] is not None for v in r[column]]
        out[column] = round(fingerprints.projection(column, np.nan_to_num(np.asarray(values, dtype=np.float64))), 8)
    out["chosen"] = round(fingerprints.projection("chosen", [r["chosen"] if r["chosen"] is not None else -1
                                                             for r in steps]), 8)  # fmt: skip
    return out


def model_fingerprint(path: Path, undetermined: str | None = None) -> dict[str, float]:
    """Projections of every tensor a learned verifier's file holds (but those whose names end with
    `undetermined`)."""
    import torch

    payload = torch.load(path, map_location="cpu", weights_only=False)
    out = {}

    def walk(prefix: str, value) -> None:
        if isinstance(value, torch.Tensor):
            if undetermined and prefix.endswith(undetermined):
                return
            out[prefix] = round(fingerprints.projection(prefix, value.detach().double().numpy()), 8)
        elif isinstance(value, dict):
            for key in sorted(value, key=str):
                walk(f"{prefix}.{key}" if prefix else str(key), value[key])
        elif isinstance(value, list | tuple):
            for i, item in enumerate(value):
                walk(f"{prefix}.{i}", item)

    walk("", {k: v for k, v in payload.items() if k != "meta"})
    assert out, f"{path}: no tensors"
    return out


def rollout_version(verifier: str, audit: bool = False) -> dict:
    from veritas_core.verifiers.base import verifier_class

    cls = verifier_class(verifier)
    version = {"rollouts": code_versions.ROLLOUT_VERSION, "verifier": cls.version}
    if cls.needs_plan:
        version["planning"] = code_versions.PLANNING_VERSION
    if cls.privileged or audit:
        version["potential"] = code_versions.POTENTIAL_VERSION
    if verifier in code_versions.MODEL_VERSIONS:
        version["model"] = code_versions.MODEL_VERSIONS[verifier]
    return version


@pytest.fixture(scope="module")
def behaviour(tiny_pretrain, tmp_path_factory):
    """Every declared step run once, tiny: an audited plain batch on two tasks, one batch per plain verifier, the
    learned verifiers trained on the audited batch (and on the demonstrations, robomonkey) and steering a batch
    each, a selection, its export, a two-step fine-tune and the audit's metrics."""
    from veritas_core.analysis.audit import audit_metrics
    from veritas_core.data.export import export_lerobot
    from veritas_core.data.selection import select_episodes
    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes
    from veritas_core.training.finetune import finetune
    from veritas_core.verifiers.base import verifier_class
    from veritas_core.verifiers.learned import IQLSettings, ScorerSettings, fit_from_store, fit_scorer_from_dataset

    _, _, pretrained = tiny_pretrain
    checkpoint = str(pretrained.checkpoint)
    root = tmp_path_factory.mktemp("behaviour")
    store = EpisodeStore(root / "store")
    out: dict[str, tuple[dict, dict, float]] = {}

    def steer(name: str, verifier: str, params: dict, specs, audit: bool = False) -> list[str]:
        settings = SteerSettings(checkpoint, 4, 4, verifier, params, {"kind": "offline"}, audit=audit,
                                 meta={"round": 1, "split": "train", "batch_id": name})  # fmt: skip
        _, rows = run_batch(settings, specs, store, workers=0)
        ids = [r["episode_id"] for r in rows]
        out[f"rollouts-{name}"] = (rollout_version(verifier, audit), batch_fingerprint(store, ids), 0.0)
        return ids

    audited = steer("first_sample-audit", "first_sample", {}, collection_episodes("stack_cube", 2, 700_000)
                    + collection_episodes("carrot_on_plate", 2, 700_000), audit=True)  # fmt: skip
    for name, (verifier, params) in PLAIN.items():
        steer(name, verifier, params, collection_episodes("stack_cube", 1, 710_000))

    camera = TabletopEnv("stack_cube", render=False).camera
    encoder = FeatureEncoder.load(checkpoint)
    models = {
        "counterfactual": verifier_class("counterfactual").fit(store, audited, root, camera=camera, k=2, steps=20),
        "foresight": verifier_class("foresight").fit(store, audited, root, camera=camera, k=2, steps=20),
        "vgps": fit_from_store(store, audited, encoder, root, IQLSettings(steps=20, hidden=32)),
        "robomonkey": fit_scorer_from_dataset(pretrained.dataset, encoder, root, ScorerSettings(steps=20, hidden=32)),
    }
    for kind, path in models.items():
        fingerprint = model_fingerprint(path, UNDETERMINED.get(kind))
        out[f"model-{kind}"] = ({"model": code_versions.MODEL_VERSIONS[kind]}, fingerprint, 0.0)
        steer(kind, kind, {"model": str(path)}, collection_episodes("stack_cube", 1, 720_000))

    steps = store.steps(audited, columns=["episode_id", "decision", "chosen", "scores", "oracle"]).to_pylist()
    metrics = audit_metrics(steps, [r for r in store.episodes(frames=False).to_pylist() if r["episode_id"] in audited])
    numbers = {k: round(float(v), 8) for k, v in metrics.items() if isinstance(v, int | float) and v is not None}
    out["learned-audit"] = (code_versions.STEP_VERSIONS["learned"], numbers, 0.0)

    selection = select_episodes(store, rule="all", rounds=[1], batches=["first_sample-audit"])
    out["select"] = (code_versions.STEP_VERSIONS["select"],
                     {"episodes": float(len(selection.episode_ids)),
                      "id": float(int(selection.selection_id[:4], 16))}, 0.0)  # fmt: skip
    dataset = export_lerobot(store, selection, encoder, root)
    out["materialise"] = (code_versions.STEP_VERSIONS["materialise"], fingerprints.dataset_fingerprint(dataset), 0.0)
    tuned = finetune(Path(checkpoint), dataset, root, steps=2, lr=1e-4, batch_size=4)
    out["finetune"] = (code_versions.STEP_VERSIONS["finetune"], fingerprints.weights_fingerprint(tuned), MAY_MOVE)
    return out


@pytest.mark.parametrize("verifier", ["first_sample-audit", *PLAIN, *LEARNED])
def test_a_rollout_batch_matches_its_declared_versions(behaviour, verifier):
    version, fingerprint, may_move = behaviour[f"rollouts-{verifier}"]
    fingerprints.check(FINGERPRINTS, f"rollouts-{verifier}", version,
                       "the rollout, planning, potential or verifier version", fingerprint, may_move)  # fmt: skip


@pytest.mark.parametrize("kind", LEARNED)
def test_a_learned_verifiers_training_matches_its_model_version(behaviour, kind):
    version, fingerprint, may_move = behaviour[f"model-{kind}"]
    fingerprints.check(FINGERPRINTS, f"model-{kind}", version, f"MODEL_VERSIONS[{kind!r}]", fingerprint, may_move)


@pytest.mark.parametrize("step", ["select", "materialise", "finetune", "learned-audit"])
def test_a_steps_result_matches_its_step_version(behaviour, step):
    version, fingerprint, may_move = behaviour[step]
    name = f"STEP_VERSIONS[{step.split('-')[0]!r}]"
    fingerprints.check(FINGERPRINTS, step, version, name, fingerprint, may_move)


def test_no_cached_steps_key_reads_source_text(monkeypatch):
    """What keeps a refactor from re-keying the store: a batch's, a declared step's and a learned model's code
    versions are computed without reading a line of source (source_hash is made to fail here), and at version 1
    they are the tokens the batches carried before, so the stores built then keep their episodes."""
    import veritas_core.hashing as hashing
    from veritas_core.pipeline import versions
    from veritas_core.verifiers.base import VERIFIER_REGISTRY

    def no_source(*args, **kwargs):
        raise AssertionError("a cached step's key read source text")

    monkeypatch.setattr(hashing, "source_hash", no_source)
    monkeypatch.setattr(versions, "source_hash", no_source)
    for verifier in VERIFIER_REGISTRY:
        for audit in (False, True):
            token = versions.rollout_code(verifier, audit)
            if code_versions.ROLLOUT_VERSION == 1 and verifier_version(verifier) == 1:
                assert token == code_versions.FIRST_ROLLOUT_TOKENS[(verifier, audit)]
    for step in versions.DECLARED_STEPS:
        assert versions.code_version(step) == code_versions.step_token(step)
    for kind in code_versions.MODEL_VERSIONS:
        assert code_versions.model_token(kind)


def verifier_version(name: str) -> int:
    from veritas_core.verifiers.base import verifier_class

    return verifier_class(name).version


def test_a_moved_version_names_new_batches():
    """Moving a version re-keys what it versions, and only that: the verifier's own, or the rollouts' for all."""
    first = code_versions.rollout_token("veritas", 1, True, False, False)
    assert code_versions.rollout_token("veritas", 2, True, False, False) != first
    assert code_versions.rollout_token("heuristic", 1, True, False, False) != first
    assert (
        code_versions.rollout_token("heuristic", 1, True, False, False)
        == code_versions.FIRST_ROLLOUT_TOKENS[("heuristic", False)]
    )
