"""Reading a few episodes' steps from a store that holds many: the scan that filters as it reads
(`EpisodeStore.steps`) against reading the whole steps table and filtering after (what it did before), side by
side, each in a fresh process so that its peak resident memory is its own."""

from __future__ import annotations

import multiprocessing
import resource
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from benchmarks.stats import summarize_seconds


def _build(root: Path, commits: int, episodes_per_commit: int, steps_per_episode: int, frame_kb: int) -> list[str]:
    from veritas_core.data.store import EpisodeStore

    store, rng, ids = EpisodeStore(root), np.random.default_rng(0), []
    for c in range(commits):
        records = []
        for e in range(episodes_per_commit):
            episode_id = f"ep-{c:04d}-{e}"
            ids.append(episode_id)
            steps = [{"episode_id": episode_id, "t": t, "decision": t // 4, "state": [0.0] * 8, "action": [0.0] * 7,
                      "chosen": 0, "scores": [0.5], "ee_px": [1.0, 2.0],
                      "frame_png": rng.bytes(frame_kb * 1024)}  # incompressible, like PNG bytes
                     for t in range(steps_per_episode)]  # fmt: skip
            records.append(SimpleNamespace(episode={"episode_id": episode_id, "batch_id": f"b{c}",
                                                    "length": steps_per_episode}, steps=steps, plan=None))  # fmt: skip
        store.append(records)
    return ids


def _read(root: str, wanted: list[str], whole_table: bool) -> tuple[float, float, int]:
    import pyarrow as pa
    import pyarrow.compute as pc
    from deltalake import DeltaTable

    from veritas_core.data.store import STEP_SCHEMA, EpisodeStore, _as_schema

    start = time.perf_counter()
    if whole_table:  # the previous implementation: read everything, then keep the wanted rows
        table = _as_schema(DeltaTable(str(Path(root) / "steps")).to_pyarrow_table(engine="datafusion"), STEP_SCHEMA)
        table = table.filter(pc.is_in(table.column("episode_id"), value_set=pa.array(wanted, pa.string())))
    else:
        table = EpisodeStore(root).steps(wanted)
    seconds = time.perf_counter() - start
    return seconds, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, table.num_rows


def _in_fresh_process(root: str, wanted: list[str], whole_table: bool) -> tuple[float, float, int]:
    """One read in a new spawned process (deltalake's runtime must not be forked: FACTS.md); its errors re-raise
    here."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        return pool.submit(_read, root, wanted, whole_table).result()


def run(commits: int = 100, episodes_per_commit: int = 6, steps_per_episode: int = 30, frame_kb: int = 20,
        wanted: int = 30, rounds: int = 3) -> dict:  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="veritas-bench-store-") as tmp:
        ids = _build(Path(tmp), commits, episodes_per_commit, steps_per_episode, frame_kb)
        chosen = [str(i) for i in np.random.default_rng(1).choice(ids, size=min(wanted, len(ids)), replace=False)]
        scan, whole = [], []
        for _ in range(rounds):  # alternate, so that machine noise hits both alike
            scan.append(_in_fresh_process(tmp, chosen, whole_table=False))
            whole.append(_in_fresh_process(tmp, chosen, whole_table=True))
    rows = {r[2] for r in scan + whole}
    if len(rows) != 1:
        raise RuntimeError(f"the two reads disagree on the rows: {sorted(rows)}")
    scan_mb, whole_mb = float(np.median([r[1] for r in scan])), float(np.median([r[1] for r in whole]))
    scan_s, whole_s = summarize_seconds([r[0] for r in scan]), summarize_seconds([r[0] for r in whole])
    return {
        "benchmark": "store",
        "store_episodes": len(ids),
        "frames_mb": len(ids) * steps_per_episode * frame_kb / 1024,
        "wanted_episodes": len(chosen),
        "rows": rows.pop(),
        "filtered_scan": scan_s | {"peak_rss_mb": scan_mb},
        "whole_table": whole_s | {"peak_rss_mb": whole_mb},
        "memory_ratio": whole_mb / scan_mb,
        "time_ratio": whole_s["median_ms"] / scan_s["median_ms"],
    }
