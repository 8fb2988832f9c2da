"""Selection rules replayed on audited decisions (veritas_core/analysis/selection_replay.py), on synthetic
decisions whose lookahead potentials are known."""

import numpy as np
import pytest

from veritas_core.analysis.selection_replay import calibration, pick_weights, replay_rules


def decisions(count: int, n: int, members: int, noise: float, seed: int = 0):
    """`count` decisions of `n` candidates: potentials drawn at random, an ensemble that reads them with
    per-member noise of `noise` (0: every member exact)."""
    rng = np.random.default_rng(seed)
    potentials = [rng.normal(size=n) for _ in range(count)]
    scores = [p[None, :] + noise * rng.normal(size=(members, n)) for p in potentials]
    episodes = [f"e{i // 10}" for i in range(count)]
    return scores, potentials, episodes


def test_an_exact_ensemble_finds_every_gain_and_harms_nothing():
    scores, potentials, episodes = decisions(200, 8, 5, noise=0.0)
    out = replay_rules(scores, potentials, episodes, rules=("argmax", "worst", "soft:0.001"), n_values=(4, 8))
    for n in ("4", "8"):
        for rule in ("argmax", "worst"):
            m = out[n]["rules"][rule]
            assert m["efficiency"] == pytest.approx(1.0) and m["harm"] == 0.0 and m["drawn"] == int(n)
            assert m["gain_ci95"][0] <= m["gain"] <= m["gain_ci95"][1]
        # a near-zero temperature is argmax, bar the weight it splits between near-equal top candidates
        assert out[n]["rules"]["soft:0.001"]["efficiency"] == pytest.approx(1.0, abs=1e-3)
    # more candidates hold more: the oracle's gain grows with n
    assert out["8"]["oracle_gain"] > out["4"]["oracle_gain"] > 0


def test_the_conservative_rule_trades_gain_for_harm_on_a_noisy_ensemble():
    scores, potentials, episodes = decisions(400, 8, 5, noise=1.5, seed=1)
    rules = replay_rules(scores, potentials, episodes, rules=("argmax", "conservative"), n_values=(8,))["8"]["rules"]
    assert rules["conservative"]["harm"] < rules["argmax"]["harm"]
    assert rules["conservative"]["drawn"] == rules["argmax"]["drawn"] == 8


def test_adaptive_draws_the_rest_only_where_the_first_draws_hold_no_sure_improvement():
    members = np.array([[0.0, 3.0, 0.0, 0.0], [0.0, 3.1, 0.0, 0.0]])  # candidate 1 surely better
    weights, drawn = pick_weights(members, "adaptive:2")
    assert drawn == 2 and weights.tolist() == [0, 1, 0, 0]
    members = np.array([[0.0, -1.0, 0.0, 2.0], [0.0, -1.0, 0.0, 2.1]])  # nothing better among the first 2
    weights, drawn = pick_weights(members, "adaptive:2")
    assert drawn == 4 and weights.tolist() == [0, 0, 0, 1]


def test_soft_best_of_n_weights_are_a_distribution_that_flattens_with_temperature():
    members = np.array([[0.0, 1.0, 2.0]])
    sharp, _ = pick_weights(members, "soft:0.1")
    flat, _ = pick_weights(members, "soft:100")
    assert sharp.sum() == pytest.approx(1.0) and flat.sum() == pytest.approx(1.0)
    assert sharp.argmax() == 2 and sharp[2] > 0.99
    assert np.allclose(flat, 1 / 3, atol=0.01)


def test_calibration_of_an_exact_ensemble_is_right_whenever_every_member_agrees():
    scores, potentials, _ = decisions(100, 4, 5, noise=0.0)
    table = calibration(scores, potentials)
    assert [row["vote"] for row in table] == [1.0]  # exact members always agree
    assert table[0]["better"] == 1.0 and table[0]["worse"] == 0.0


def test_a_trace_that_reads_the_outcome_lifts_a_noisy_student_and_alone_finds_everything():
    from veritas_core.analysis.selection_replay import trace_combination

    scores, potentials, episodes = decisions(200, 8, 5, noise=2.0, seed=2)
    exact = [p.copy() for p in potentials]
    out = trace_combination(scores, exact, potentials, episodes, weights=(0.0, 1.0, float("inf")))
    assert out["trace alone"]["efficiency"] == pytest.approx(1.0) and out["trace alone"]["kendall_tau"] == 1.0
    assert out["w=0"]["efficiency"] < out["w=1"]["efficiency"] < 1.0
    # w = 0 is the student's own argmax
    assert out["w=0"]["gain"] == pytest.approx(replay_rules(scores, potentials, episodes, ("argmax",), (8,))["8"]
                                               ["rules"]["argmax"]["gain"])  # fmt: skip
