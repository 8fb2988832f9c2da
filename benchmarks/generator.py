"""Sampling latency of a generator for N = 1, 8 and 32 chunks in one batched call, and the N=8 / N=1 ratio.

The N values are interleaved round by round so that machine noise hits all of them alike; medians are reported.
"""

from __future__ import annotations

from benchmarks.stats import summarize_seconds

N_VALUES = (1, 8, 32)


def run(checkpoint: str, rounds: int = 15, task: str = "carrot_on_plate", device: str = "cpu") -> dict:
    import torch

    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator

    torch.set_num_threads(1)
    generator = LeRobotGenerator(checkpoint, device=device)
    env = TabletopEnv(task)
    observation = env.reset(layout=0)
    for n in N_VALUES:  # warm-up: first calls allocate
        generator.sample(observation, env.instruction, n, seed=0)
    seconds: dict[int, list[float]] = {n: [] for n in N_VALUES}
    # LeRobot diffusion encodes the frame once for the N candidates; the tiled call (N encodings), interleaved in
    # the same rounds, is what that saves
    once = generator._encodes_once()
    tiled: list[float] = []
    for r in range(rounds):
        for n in N_VALUES:
            generator.reset()
            seconds[n].append(generator.sample(observation, env.instruction, n, seed=r).seconds)
        if once:
            generator.reset()
            generator.encode_once = False
            tiled.append(generator.sample(observation, env.instruction, 8, seed=r).seconds)
            generator.encode_once = True
    env.close()
    latency = {f"n_{n}": summarize_seconds(s) for n, s in seconds.items()}
    extra = {}
    if once:
        latency["n_8_tiled"] = summarize_seconds(tiled)
        extra["ratio_n8_tiled_over_n8"] = latency["n_8_tiled"]["median_ms"] / latency["n_8"]["median_ms"]
    return extra | {
        "benchmark": "generator",
        "checkpoint": str(checkpoint),
        "device": device,
        "parameters": generator.parameter_count,
        "chunk_length": generator.chunk_length,
        "latency": latency,
        "ratio_n8_over_n1": latency["n_8"]["median_ms"] / latency["n_1"]["median_ms"],
        "ratio_n32_over_n1": latency["n_32"]["median_ms"] / latency["n_1"]["median_ms"],
    }
