"""The suite's self-check: the scripted expert's success per task on the fixed configurations and on random
layouts, with 95% intervals and the failures listed (`veritas sim expert`). It reads the expert's episodes
(envs/expert_episodes.py) and reports them, so it sits with the other reports, above the envs it runs."""

from __future__ import annotations

from veritas_core.analysis.stats import rate_with_interval
from veritas_core.envs.expert_episodes import expert_success_job
from veritas_core.envs.tabletop.corpus import CORPUS
from veritas_core.envs.tabletop.tasks import TASKS
from veritas_core.envs.workers import map_in_workers


def expert_success_report(
    seeds: int = 100, noise: float = 0.0, workers: int = 2, fixed: int | None = None, corpus: bool = False
) -> dict:
    """Expert success per task on the fixed configurations (all 24, or the first `fixed`) and on `seeds` random
    layouts, with 95% CIs and the failures listed. Jobs are (task, a third of the layouts) on spawned workers.
    `corpus`: every pretraining-corpus pair instead of the evaluation tasks, each episode by a styled operator."""
    tasks = CORPUS if corpus else TASKS
    jobs = []
    for name, task in tasks.items():
        half = seeds // 2
        jobs += [
            (name, list(range(task.n_fixed_layouts if fixed is None else fixed)), [], noise, corpus),
            (name, [], list(range(half)), noise, corpus),
            (name, [], list(range(half, seeds)), noise, corpus),
        ]
    episodes: dict[str, dict[str, list]] = {name: {"fixed": [], "random": []} for name in tasks}
    for (name, *_), outcome in zip(jobs, map_in_workers(expert_success_job, jobs, workers), strict=True):
        episodes[name]["fixed"] += [e for e in outcome if "/fixed/" in e[0]]
        episodes[name]["random"] += [e for e in outcome if "/random/" in e[0]]
    report: dict = {"noise": noise, "seeds_per_task": seeds, "styled": corpus, "tasks": {}}
    for name, splits in episodes.items():
        entry = report["tasks"][name] = {}
        for split, outcome in splits.items():
            wins = sum(ok for _, ok, _ in outcome)
            entry[split] = rate_with_interval(wins, len(outcome)) if outcome else None
            entry[f"{split}_failures"] = [(label, reason) for label, ok, reason in outcome if not ok]
    return report
