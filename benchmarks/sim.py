"""Control steps per second of the tabletop suite, with and without rendering, in 1 and 2 spawned workers.

Each worker runs the scripted expert continuously (real contacts, real grasps) and times blocks of control steps;
throughput with W workers is the sum over workers of steps / median block time, measured while all W run at once.
The scaling ratio is throughput(2 workers) / throughput(1 worker), measured in the same invocation.
"""

from __future__ import annotations

import statistics
import time

from benchmarks.stats import summarize_seconds
from veritas_core.envs.workers import map_in_workers


def _worker(task: str, render: bool, block_steps: int, blocks: int, start_at: float) -> list[float]:
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.envs.tabletop.expert import ScriptedExpert

    env = TabletopEnv(task, render=render)
    seed = 0
    obs = env.reset(seed=seed)
    expert = ScriptedExpert(env.task, seed=seed)
    env.step(expert.act(obs))  # warm up the renderer
    while time.time() < start_at:  # start all workers together, after every spawn has finished
        time.sleep(0.005)
    seconds = []
    for _ in range(blocks):
        start = time.perf_counter()
        for _ in range(block_steps):
            result = env.step(expert.act(obs))
            obs = result.observation
            if result.done:
                seed += 1
                obs = env.reset(seed=seed)
                expert = ScriptedExpert(env.task, seed=seed)
        seconds.append(time.perf_counter() - start)
    env.close()
    return seconds


def run(task: str = "carrot_on_plate", block_steps: int = 30, blocks: int = 8, spawn_wait_s: float = 8.0) -> dict:
    results: dict = {"benchmark": "sim", "task": task, "block_steps": block_steps, "blocks": blocks}
    for render in (False, True):
        key = "render" if render else "no_render"
        results[key] = {}
        for workers in (1, 2):
            start_at = time.time() + spawn_wait_s
            per_worker = map_in_workers(
                _worker, [(task, render, block_steps, blocks, start_at)] * workers, workers=workers
            )
            throughput = sum(block_steps / statistics.median(s) for s in per_worker)
            results[key][f"workers_{workers}"] = {
                "steps_per_s": throughput,
                "block": summarize_seconds([x for s in per_worker for x in s]),
            }
        one, two = results[key]["workers_1"]["steps_per_s"], results[key]["workers_2"]["steps_per_s"]
        results[key]["scaling_2_over_1"] = two / one
    results["render_cost_ratio"] = (
        results["no_render"]["workers_1"]["steps_per_s"] / results["render"]["workers_1"]["steps_per_s"]
    )
    return results
