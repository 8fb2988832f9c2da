"""PRIVILEGED, simulation only. The audit of an episode that ran unaudited, by deterministic replay.

The audit (steering/episode.py) scores every decision's N candidates with the privileged lookahead beside the
verifier that chose, without changing the choice. Inline it costs about 3x an unaudited episode, and a round's
collection audit is read only by what comes after the round (the next round's learned verifier trains on it, and
the collecting verifier's Kendall tau is measured on it). So a round collects unaudited and the audit is done here
when something first reads it: reset the episode's layout, execute its logged actions, and at each decision run
the lookahead on the logged candidates from the state the episode was in. The physics is deterministic, so the
replay passes through the same states; it checks every step's logged proprioception and the final success, and
refuses (ReplayDiverged, naming the episode and step) rather than label a decision from another state.

The labels go to the store's `audits` table (data/store.py), where every reader of the `oracle` column finds them.
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

# the replay passes through the very states the episode did (the same binary, the same actions); a tolerance, not
# equality, so that a store moved between machines whose float arithmetic differs in the last bit still replays
STATE_TOLERANCE = 1e-6


class ReplayDiverged(RuntimeError):
    pass


def replay_audit_episode(env, episode: dict, steps: list[dict]) -> list[dict]:
    """The audit rows (episode_id, decision, oracle, method) of one logged episode, replayed in `env` (a
    TabletopEnv of its task; rendering off is fine: rendering never changes the simulation). `steps`: its step
    rows in t order with state, action, decision and candidates."""
    from veritas_core.envs.tabletop.potential import Lookahead

    episode_id = episode["episode_id"]
    env.reset(layout=episode["layout"], seed=None if episode["layout"] is not None else episode["seed"])
    lookahead, rows, result = Lookahead(env), [], None
    try:
        for row in steps:
            state = env.observe_state()
            gap = float(np.max(np.abs(state - np.asarray(row["state"], dtype=float))))
            if not gap <= STATE_TOLERANCE:
                raise ReplayDiverged(
                    f"episode {episode_id} ({episode['label']}): the replay left the logged "
                    f"states at step {row['t']} (proprioception off by {gap:.3g}); it cannot be "
                    "audited by replay here: audit it at collection (a condition with audit=true)"
                )
            if row["candidates"] is not None:
                chunks = np.asarray(row["candidates"], dtype=float)
                chunks = chunks.reshape(len(chunks), -1, 7)
                horizon = min(int(episode["exec_horizon"]), chunks.shape[1])
                potentials, _ = lookahead.potentials(chunks, horizon)
                rows.append({"episode_id": episode_id, "decision": int(row["decision"]),
                             "oracle": [float(v) for v in potentials], "method": "replay"})  # fmt: skip
            result = env.step(np.asarray(row["action"], dtype=float))
    finally:
        lookahead.close()
    if result is None or bool(result.info["success"]) != bool(episode["success"]):
        raise ReplayDiverged(f"episode {episode_id} ({episode['label']}): the replay ended "
                             f"{'without' if episode['success'] else 'with'} the logged success")  # fmt: skip
    return rows


def replay_job(task: str, image_size: int, episodes: list[dict], steps: dict[str, list[dict]]) -> list[dict]:
    """Worker job: the audit rows of `episodes` (one task), each replayed from its logged `steps`."""
    from veritas_core.envs.tabletop.env import TabletopEnv

    env = TabletopEnv(task, image_size=image_size, render=False)
    try:
        return [row for e in episodes for row in replay_audit_episode(env, e, steps[e["episode_id"]])]
    finally:
        env.close()


def unaudited(store, rows: list[dict]) -> list[dict]:
    """The episode rows that carry no audit: not audited at collection (no audit time) nor by replay since."""
    from veritas_core.data.store import labelled_ids

    done = labelled_ids(store, rows)
    return [r for r in rows if r["episode_id"] not in done]


def replay_audit(store, rows: list[dict], version: int | None, *, image_size: int, workers: int = 0,
                 per_job: int = 5, on_progress=None) -> dict:  # fmt: skip
    """Audit by replay every episode of `rows` (episode rows of the store) that carries no audit yet, committing
    each finished job's labels (a killed replay keeps what it committed and the next one does the rest).
    `workers` > 0: the jobs go to this process's shared rollout pool (steering.batch.shared_pool)."""
    todo = unaudited(store, rows)
    start, decisions = time.perf_counter(), 0
    if not todo:
        return {"episodes": len(rows), "replayed": 0, "decisions": 0, "seconds": 0.0}
    columns = ["decision", "state", "action", "candidates"]
    by_episode: dict[str, list[dict]] = defaultdict(list)
    for row in store.steps([r["episode_id"] for r in todo], version, columns=columns).to_pylist():
        by_episode[row["episode_id"]].append(row)
    jobs = []
    for task in sorted({r["task"] for r in todo}):
        mine = sorted((r for r in todo if r["task"] == task), key=lambda r: r["episode_id"])
        for i in range(0, len(mine), per_job):
            part = mine[i : i + per_job]
            jobs.append((task, image_size, part, {r["episode_id"]: by_episode[r["episode_id"]] for r in part}))
    done = 0

    def commit(audit_rows: list[dict], episodes: int) -> None:
        nonlocal decisions, done
        store.append_audits(audit_rows)
        decisions += len(audit_rows)
        done += episodes
        if on_progress:
            on_progress("episodes", done, len(todo))

    if workers == 0:
        for job in jobs:
            commit(replay_job(*job), len(job[2]))
    else:
        from concurrent.futures import as_completed

        from veritas_core.steering.batch import shared_pool

        futures = {shared_pool(workers).submit(replay_job, *job): job for job in jobs}
        for future in as_completed(futures):
            commit(future.result(), len(futures[future][2]))
    return {"episodes": len(rows), "replayed": len(todo), "decisions": decisions,
            "seconds": round(time.perf_counter() - start, 2)}  # fmt: skip
