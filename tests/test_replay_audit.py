"""The audit by deterministic replay: a collection run unaudited, labelled later, carries the labels an audit
while it ran would have logged, and the store's readers find them."""

from __future__ import annotations

import copy
from types import SimpleNamespace

import numpy as np
import pytest
from decoys import ExpertAmongDecoys

from veritas_core.steering.episode import EpisodeSpec, run_steered_episode


@pytest.fixture(scope="module")
def env():
    from veritas_core.envs.tabletop.env import TabletopEnv

    e = TabletopEnv("carrot_on_plate", image_size=128)
    yield e
    e.close()


def episode(env, audit: bool, layout: int = 0):
    from veritas_core.planning.planners import OfflinePlanner
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", layout, None, sample_seed=layout)
    return run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("veritas", depth_aware=True),
                               OfflinePlanner(), spec, n=4, exec_horizon=1, audit=audit,
                               meta={"batch_id": f"b{int(audit)}"})  # fmt: skip


def test_a_replay_labels_every_decision_as_the_audit_while_collecting_did(env, tmp_path):
    from veritas_core.data.store import EpisodeStore, Store, labelled_ids
    from veritas_core.steering.replay_audit import replay_audit

    inline, plain = episode(env, audit=True), episode(env, audit=False)
    # the audit never changes a choice: the same actions, the same outcome
    assert [s["action"] for s in inline.steps] == [s["action"] for s in plain.steps]
    assert plain.episode["success"] and plain.episode["audit_s"] == 0
    store = EpisodeStore(tmp_path / "store")
    assert isinstance(store, Store)  # the protocol the pipeline reads and writes through
    version = store.append([inline, plain], round=1, split="train")
    rows = store.episodes(frames=False).to_pylist()
    plain_id = plain.episode["episode_id"]
    assert labelled_ids(store, rows) == {inline.episode["episode_id"]}
    assert all(s["oracle"] is None for s in store.steps([plain_id], columns=["oracle"]).to_pylist())

    result = replay_audit(store, rows, version, image_size=128)
    assert result["replayed"] == 1 and result["decisions"] == plain.episode["decisions"]
    assert labelled_ids(store, rows) == {r["episode_id"] for r in rows}
    replayed = store.steps([plain_id], columns=["oracle"]).to_pylist()  # every step row of a decision, as inline
    assert [s["oracle"] for s in replayed] == [s["oracle"] for s in inline.steps]
    assert replayed[0]["decision"] == 0  # the join's column is read with the labels
    # a second replay finds nothing to do, and labels are never written twice
    assert replay_audit(store, rows, version, image_size=128)["replayed"] == 0
    assert store.append_audits([{"episode_id": plain_id, "decision": 0, "oracle": [0.0] * 4}]) is None
    assert len(store.audits([plain_id])) == plain.episode["decisions"]
    # readers that never ask for the labels read no audits (and no decision column they did not ask for)
    assert store.steps([plain_id], columns=["action"]).column_names == ["episode_id", "t", "action"]


def test_a_replay_that_leaves_the_logged_states_refuses(env):
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.replay_audit import ReplayDiverged, replay_audit_episode

    record = episode(env, audit=False, layout=3)
    steps = copy.deepcopy(record.steps)
    steps[1]["action"] = (np.asarray(steps[1]["action"]) + np.array([0.02, 0, 0, 0, 0, 0, 0])).tolist()
    shadow = TabletopEnv("carrot_on_plate", image_size=128, render=False)
    try:
        assert len(replay_audit_episode(shadow, record.episode, record.steps)) == record.episode["decisions"]
        with pytest.raises(ReplayDiverged, match=r"at step 2 \(proprioception off by"):
            replay_audit_episode(shadow, record.episode, steps)
        lied = record.episode | {"success": not record.episode["success"]}
        with pytest.raises(ReplayDiverged, match="logged success"):
            replay_audit_episode(shadow, lied, record.steps)
    finally:
        shadow.close()


def test_a_parameter_added_later_keys_nothing_while_it_is_left_at_none():
    """train-verifier and audit-collection took `audits` after their results were keyed: a call without replay
    audits keeps the key (and the cached model) it had; one with them is keyed on them."""
    from tasks.steps import content_key

    context = SimpleNamespace(task=SimpleNamespace(name="train-verifier"))
    before = {"verifier": "counterfactual", "store": "/s", "store_version": 3, "batch_ids": ["a"], "options": None}
    assert content_key(context, before | {"audits": None}) == content_key(context, before)
    assert content_key(context, before | {"audits": ["x"]}) != content_key(context, before)
    assert content_key(context, before | {"options": {}}) != content_key(context, before)  # only listed ones


def test_rounds_recorded_when_collections_were_audited_inline_are_kept_as_recorded():
    """A sim-labelled round now runs other batches (its collection unaudited): its key moves, so a lineage whose
    rounds collected audited keeps them as recorded instead of walking them again into other rounds. A lineage
    collecting with any other verifier ran the same batches before and after: its keys stay."""
    from flows.flywheel import round_code
    from veritas_core.config import ExperimentConfig

    def code(verifier: str) -> dict:
        return round_code(ExperimentConfig.model_validate({"name": "q", "verifier": {"name": verifier}}))

    assert code("counterfactual")["collection_audit"] == "replay"
    assert "collection_audit" not in code("veritas") and "collection_audit" not in code("foresight")


def test_an_analysis_of_a_collection_not_audited_yet_says_so():
    """label-scaling and the input ceiling read ROUND:VERIFIER collections' labels: a round's collection with none
    yet (the last round's, until the next round replays it) is named, not read as no episodes."""
    from veritas_core.analysis.analyses import audited_collection
    from veritas_core.analysis.registry import AnalysisError

    row = {"checkpoint_id": "pt-1", "split": "train", "verifier": "counterfactual"}
    rows = [row | {"episode_id": "a", "round": 1, "audited": True}, row | {"episode_id": "b", "round": 2,
                                                                            "audited": False}]  # fmt: skip
    assert audited_collection(rows, "pt-1", "1:counterfactual") == ["a"]
    with pytest.raises(AnalysisError, match="2:counterfactual: 1 collection episodes of pt-1, none audited yet"):
        audited_collection(rows, "pt-1", "1:counterfactual+2:counterfactual")
    assert audited_collection(rows, "pt-1", "3:counterfactual") == []  # nothing collected: nothing to say


def test_the_last_rounds_collection_is_audited_on_request_and_the_next_round_finds_its_labels(env, tmp_path):
    """`veritas rounds --audit`: the last round's unaudited collection replayed now, its collecting verifier's tau
    recorded on the round's manifest entry (the lineage's rows show it), asked again it is read, not replayed; the
    labels are the store's, so the next round's replay finds nothing to do. Refused while a run holds the lineage,
    and for a verifier that learns no simulator labels."""
    import json

    from veritas_core.config import ExperimentConfig
    from veritas_core.data.store import EpisodeStore, batch_rows
    from veritas_core.pipeline.flywheel import audit_by_replay, audit_last_round, collection_audit
    from veritas_core.pipeline.lineage import Lineage, LineageBusy, lineage_rows

    record = episode(env, audit=False, layout=2)
    store = EpisodeStore(tmp_path / "store")
    version = store.append([record], round=1, split="train")
    config = ExperimentConfig.model_validate({"name": "replayed", "sim": {"image_size": 128}})
    line = Lineage(tmp_path, "replayed")
    line.start(config, "/base")
    rate = {"rate": 1.0, "successes": 1, "trials": 1, "ci95_low": 0.2, "ci95_high": 1.0}
    summary = {
        "verifier": "counterfactual",
        "collect": [{"batch_id": "b0", "store_version": version, "trials": 1, "successes": 1}],
        "eval": {"base": {"overall": rate}},
        "checkpoint_in": "/base",
        "checkpoint_out": "/base",
        "differences": {},
        "selection": {"episodes": 1},
        "dataset": {"episodes": 1},
        "collection_audit": None,
    }
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    line.record({"round": 1, "checkpoint_in": "/base", "checkpoint_out": "/base",
                 "summary": str(tmp_path / "summary.json"), "report": "r.md"})  # fmt: skip
    assert lineage_rows(line.load())[1]["verifier_tau"] is None  # no round after it has audited it

    with line.hold(2), pytest.raises(LineageBusy, match="lineage replayed is held by pid"):
        audit_last_round(config, line)
    audited = audit_last_round(config, line)
    assert audited["round"] == 1 and audited["decisions"] == record.episode["decisions"]
    assert audited["kendall_tau"] is not None
    assert audited == {"round": 1, "method": "replay, on request"} | collection_audit(str(tmp_path / "store"),
                                                                                      version, ["b0"])  # fmt: skip
    assert lineage_rows(line.load())[1]["verifier_tau"] == audited["kendall_tau"]
    from veritas_core.pipeline.lineage import write_lineage_files

    write_lineage_files(line, per_task=1)  # what `veritas rounds --audit` redraws: the summary carries the tau
    written = json.loads((line.folder / "summary.json").read_text())
    assert written["rounds"][1]["verifier_tau"] == audited["kendall_tau"] and (line.folder / "report.md").is_file()
    assert audit_last_round(config, line) == audited  # recorded: read back, not replayed
    rows = batch_rows(store, ["b0"], version)
    assert audit_by_replay(config, str(tmp_path / "store"), version, ["b0"])["replayed"] == 0  # the next round's
    assert len(store.audits([rows[0]["episode_id"]])) == record.episode["decisions"]

    (tmp_path / "summary.json").write_text(json.dumps(summary | {"verifier": "veritas"}))
    manifest = line.load()
    manifest["rounds"][0].pop("collection_audit")
    line._write(manifest)
    with pytest.raises(ValueError, match="learns no simulator labels"):
        audit_last_round(config, line)
