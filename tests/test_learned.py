"""The V-GPS-style baseline: IQL recovers a known preference on a toy problem, trains from store episodes, and
steers an episode through the Verifier interface."""

from __future__ import annotations

import numpy as np
import pytest


def test_iql_learns_which_action_leads_to_success():
    from veritas_core.verifiers.learned import IQLSettings, train_iql

    # One-step episodes: success (reward 1) exactly when the action's first coordinate is positive.
    rng = np.random.default_rng(0)
    s = rng.normal(size=(2000, 4))
    a = rng.normal(size=(2000, 2))
    r = (a[:, 0] > 0).astype(float)
    model, losses = train_iql(s, a, r, s, np.ones(2000), IQLSettings(steps=600, hidden=64, batch_size=128))
    probe = rng.normal(size=(200, 4))
    good = model.q(probe, np.tile([1.0, 0.0], (200, 1)))
    bad = model.q(probe, np.tile([-1.0, 0.0], (200, 1)))
    assert (good > bad).mean() > 0.95 and good.mean() > 0.7 and bad.mean() < 0.3
    assert np.isfinite(losses["q_loss"]) and np.isfinite(losses["v_loss"])


def test_iql_propagates_a_terminal_reward_back_through_an_episode():
    from veritas_core.verifiers.learned import IQLSettings, train_iql

    # A 5-state chain: 'right' (a = +1) moves towards the goal (reward at the end), 'left' stays put.
    s, a, r, s2, d = [], [], [], [], []
    for pos in range(5):
        for move in (1.0, -1.0):
            nxt = min(pos + 1, 5) if move > 0 else pos
            s.append([pos / 5])
            a.append([move])
            r.append(1.0 if nxt == 5 else 0.0)
            s2.append([nxt / 5])
            d.append(1.0 if nxt == 5 else 0.0)
    model, _ = train_iql(np.array(s * 50), np.array(a * 50), np.array(r * 50), np.array(s2 * 50),
                         np.array(d * 50), IQLSettings(steps=1500, hidden=64, gamma=0.9, expectile=0.9))  # fmt: skip
    q_right = model.q(np.array([[0.0]]), np.array([[1.0]]))[0]
    q_left = model.q(np.array([[0.0]]), np.array([[-1.0]]))[0]
    assert q_right > q_left and 0.3 < q_right < 1.0  # about gamma^4 = 0.66 from the start


def test_vgps_trains_from_store_episodes_and_steers(tiny_pretrain, tmp_path):
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes
    from veritas_core.verifiers import make_verifier
    from veritas_core.verifiers.learned import IQLSettings, fit_from_store, load_model

    store = EpisodeStore(tmp_path / "store")
    ckpt = str(tiny_pretrain[2].checkpoint)
    base = SteerSettings(ckpt, 1, 4, "first_sample", {}, {"kind": "offline"}, meta={"round": 0, "split": "train"})
    run_batch(base, collection_episodes("stack_cube", 2, 500_000), store, workers=0)
    ids = store.episodes().column("episode_id").to_pylist()
    encoder = FeatureEncoder.load(ckpt)
    path = fit_from_store(store, ids, encoder, tmp_path, IQLSettings(steps=50, hidden=32))
    _, _, meta = load_model(path)
    assert meta["episodes"] == 2 and meta["transitions"] == sum(store.episodes().column("length").to_pylist())
    assert fit_from_store(store, ids, encoder, tmp_path, IQLSettings(steps=50, hidden=32)) == path  # reused
    steered = SteerSettings(ckpt, 3, 4, "vgps", {"model": str(path), "beta": 0.5}, {"kind": "offline"},
                            meta={"round": 0, "split": "eval"})  # fmt: skip
    _, rows = run_batch(steered, collection_episodes("stack_cube", 1, 600_000), store, workers=0)
    assert rows[0]["verifier"] == "vgps" and rows[0]["n"] == 3
    with pytest.raises(ValueError, match="needs model="):
        make_verifier("vgps")


def test_action_scorer_prefers_actions_near_the_demonstrated_ones():
    from veritas_core.verifiers.learned import ScorerSettings, train_action_scorer

    rng = np.random.default_rng(1)
    s = rng.normal(size=(3000, 3))
    a = np.stack([s[:, 0], -s[:, 1]], axis=1)  # the "expert" action is a function of the state
    scorer, losses = train_action_scorer(s, a, ScorerSettings(steps=800, hidden=64, batch_size=128))
    probe = rng.normal(size=(300, 3))
    expert = np.stack([probe[:, 0], -probe[:, 1]], axis=1)
    off = expert + rng.choice([-1.0, 1.0], size=expert.shape) * 0.8
    assert (scorer.score(probe, expert) > scorer.score(probe, off)).mean() > 0.85 and np.isfinite(losses["loss"])


def test_robomonkey_proposals_follow_the_samples_and_it_steers(tiny_pretrain, tmp_path):
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes
    from veritas_core.verifiers import make_verifier
    from veritas_core.verifiers.base import VerifierContext
    from veritas_core.verifiers.learned import ScorerSettings, fit_scorer_from_dataset

    ckpt = tiny_pretrain[2].checkpoint
    path = fit_scorer_from_dataset(tiny_pretrain[2].dataset, FeatureEncoder.load(ckpt), tmp_path,
                                   ScorerSettings(steps=50, hidden=32))  # fmt: skip
    verifier = make_verifier("robomonkey", model=str(path), k=6)
    rng = np.random.default_rng(0)
    chunks = rng.normal(scale=0.01, size=(4, 8, 7))
    chunks[:, :, 6] = [[1.0], [1.0], [1.0], [-1.0]]  # three of four say close
    proposed = verifier.propose(VerifierContext(np.zeros(7)), chunks)
    assert proposed.shape == (10, 8, 7) and np.array_equal(proposed[:4], chunks)
    assert (proposed[4:, :, 6] == 1.0).all()  # the majority's gripper command
    spread = proposed[4:, 0, :6].std(axis=0)
    assert (spread > 0).all() and (spread < 0.05).all()  # around the samples, not anywhere
    store = EpisodeStore(tmp_path / "store")
    settings = SteerSettings(str(ckpt), 3, 4, "robomonkey", {"model": str(path), "k": 4}, {"kind": "offline"},
                             meta={"round": 0, "split": "eval"})  # fmt: skip
    _, rows = run_batch(settings, collection_episodes("stack_cube", 1, 600_000), store, workers=0)
    chosen = store.steps(columns=["chosen", "scores"]).to_pylist()
    assert rows[0]["verifier"] == "robomonkey" and all(len(r["scores"]) == 3 + 4 for r in chosen)
