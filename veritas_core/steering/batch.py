"""Parallel steered rollouts into the episode store: a batch of episodes over spawned worker processes.

Each job (a few episodes of one task) runs in a worker that builds its own env, generator, planner and verifier,
writes one MCAP file per episode and returns whole episode records. The parent commits each job's episodes to the
store as the job finishes, so the store only ever holds whole episodes: a worker killed mid-episode loses that
job's episodes (reported in the error), never leaves part of one, and the next batch commits normally.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from veritas_core.config import PlannerConfig
from veritas_core.data.mcap_log import write_episode_mcap
from veritas_core.dataset_format import PolicyLayout
from veritas_core.envs.registry import make_env
from veritas_core.envs.workers import spawn_pool
from veritas_core.planning.planners import make_planner
from veritas_core.runtime_env import data_root
from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
from veritas_core.verifiers import make_verifier
from veritas_core.verifiers.base import verifier_class


class BatchError(RuntimeError):
    """Some jobs of a batch did not finish; the episodes of the jobs that did are committed."""

    def __init__(self, message: str, version: int | None, committed: int) -> None:
        super().__init__(message)
        self.version, self.committed = version, committed


@dataclass(frozen=True)
class SteerSettings:
    checkpoint: str
    n: int
    exec_horizon: int
    verifier: str
    verifier_params: dict
    planner: dict  # PlannerConfig as a dict
    noise_scale: float = 1.0
    image_size: int = 128
    mcap_dir: str | None = None
    meta: dict | None = None  # columns for every episode row: config_hash, checkpoint_id, round, split, ...
    audit: bool = False  # log the privileged lookahead's potential of every candidate (sim only)
    data_root: str | None = None  # where a learned verifier's relative `model=` path lives (not part of any key)
    device: str = "cpu"  # where the generator runs (generator.device): not part of any key, like the data root
    layout: dict | None = None  # generator.features of a policy trained elsewhere (PolicyLayout); None: identity
    frames: str = "every_step"  # which camera frames are rendered and stored (steering/episode.py FRAME_POLICIES)

    @property
    def privileged(self) -> bool:
        """Whether the verifier or the planner reads simulator state (a reference, never a data-selection rule
        unless a config allows it)."""
        cls = verifier_class(self.verifier)
        return cls.privileged or (cls.needs_plan and self.planner.get("kind") == "oracle")

    @classmethod
    def from_config(cls, experiment, checkpoint: str, mcap_dir: str | None, meta: dict) -> SteerSettings:
        """The experiment's steering: its verifier (the section fields it declares in `config_params`, then params),
        N, horizon, planner and generator noise scale."""
        v, layout = experiment.verifier, experiment.generator.features.layout()
        params = {**{k: getattr(v, k) for k in verifier_class(v.name).config_params}, **v.params}
        return cls(str(checkpoint), experiment.steer.n, experiment.steer.exec_horizon, v.name, params,
                   experiment.planner.model_dump(mode="json"), experiment.generator.noise_scale,
                   experiment.sim.image_size, mcap_dir, meta, v.audit, device=experiment.generator.device,
                   layout=None if layout.identity else layout.to_dict())  # fmt: skip


def steer_job(settings: SteerSettings, specs: list[EpisodeSpec]) -> list:
    """Worker job: the episodes `specs` (one task), each a whole `EpisodeRecord` (frames dropped)."""
    import torch

    from veritas_core.generators.lerobot_adapter import LeRobotGenerator  # lazy: it imports torch (import cost)

    torch.set_num_threads(1)
    weights = Path(settings.checkpoint) / "model.safetensors"
    stamp = (weights.stat().st_size, weights.stat().st_mtime_ns) if weights.is_file() else None
    layout = PolicyLayout.from_dict(settings.layout)
    generator = _kept(
        ("generator", settings.checkpoint, stamp, settings.device, settings.noise_scale, layout),
        lambda: LeRobotGenerator(
            settings.checkpoint, device=settings.device, noise_scale=settings.noise_scale, layout=layout
        ),
    )
    env = _kept(("env", specs[0].task, settings.image_size),
                lambda: make_env(specs[0].task, image_size=settings.image_size))  # fmt: skip
    planner_config = PlannerConfig(**settings.planner)
    needs_plan = verifier_class(settings.verifier).needs_plan
    planner = make_planner(planner_config, cache_dir=data_root() / "vlm_cache") if needs_plan else None
    params = resolve_model_path(
        settings.verifier_params, Path(settings.data_root) if settings.data_root else data_root()
    )
    records = []
    for spec in specs:
        verifier = make_verifier(settings.verifier, **params)
        record = run_steered_episode(
            env, generator, verifier, planner, spec, n=settings.n, exec_horizon=settings.exec_horizon,
            meta=settings.meta, keep_frames=False, audit=settings.audit, frames=settings.frames,
        )  # fmt: skip
        record.episode["verifier_params"] = json.dumps(settings.verifier_params, sort_keys=True)
        record.episode["planner"] = planner_config.kind if needs_plan else None
        if settings.mcap_dir:
            path = Path(settings.mcap_dir) / f"{record.episode['episode_id']}.mcap"
            meta = {"episode_id": record.episode["episode_id"], "task": spec.task, "label": spec.label,
                    **{k: v for k, v in (settings.meta or {}).items() if v is not None}}  # fmt: skip
            record.episode["mcap_path"] = str(write_episode_mcap(path, record, env.camera, meta))
        records.append(record)
    if not _KEEPS:
        env.close()
    return records


# A worker of the shared pool keeps what its jobs build (the generator of the last checkpoint, one env per task)
# for the jobs after them: a batch is 4 jobs, a round 24 batches, and each rebuilt its policy (1-2 s) and env.
# Elsewhere (a fresh pool, in this process) nothing is kept: tests rebuild checkpoints at the same path.
_KEEPS = False
_KEPT: dict[tuple, object] = {}


def _keep_what_jobs_build() -> None:
    global _KEEPS
    _KEEPS = True


def _kept(key: tuple, build: Callable[[], object]):
    if not _KEEPS:
        return build()
    if key not in _KEPT:
        if key[0] == "generator":  # one policy at a time: a round moves from the base to the fine-tuned one
            for old in [k for k in _KEPT if k[0] == "generator"]:
                del _KEPT[old]
        _KEPT[key] = build()
    return _KEPT[key]


_SHARED: dict[int, ProcessPoolExecutor] = {}
_SHARED_LOCK = threading.Lock()


def shared_pool(workers: int, *, broken: ProcessPoolExecutor | None = None) -> ProcessPoolExecutor:
    """This process's pool of `workers` spawned rollout processes, started on first use and kept for every batch
    after it, whichever thread submits: a spawned worker spends seconds importing torch and LeRobot before its
    first episode, and a flywheel round's 24 batches each started one (about 23 s of a 42 s evaluation batch
    on the quickstart). `broken`: a pool a killed worker broke, replaced by a new one unless another thread
    replaced it already."""
    with _SHARED_LOCK:
        pool = _SHARED.get(workers)
        if pool is None or pool is broken or _lost_a_worker(pool):
            if pool is not None:
                _tear_down(pool)
            pool = spawn_pool(workers, initializer=_keep_what_jobs_build)
            _SHARED[workers] = pool
        return pool


def _tear_down(pool: ProcessPoolExecutor) -> None:
    """Retire a pool that lost a worker. Its surviving workers are killed first: they are idle (a pool is replaced
    between batches, and a job commits only whole episodes), and CPython 3.12's executor can otherwise deadlock
    (seen in CI: its manager thread joins a survivor that never exits while holding the lock the pool's collection
    callback waits for, so the thread that dropped the pool hung for good)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.exitcode is None:
            process.kill()
    pool.shutdown(wait=False, cancel_futures=True)


def _lost_a_worker(pool: ProcessPoolExecutor) -> bool:
    """Whether a kept pool is broken or about to be: a worker that died between batches (killed, out of memory)
    is noticed by the executor's manager thread only some time later, and a batch submitted in that window
    loses every job to BrokenProcessPool. Looking at the processes themselves closes the window."""
    if getattr(pool, "_broken", False):
        return True
    return any(process.exitcode is not None for process in (getattr(pool, "_processes", None) or {}).values())


def resolve_model_path(params: dict, root: Path) -> dict:
    """A learned verifier's `model=` given relative to the data root (as conditions name it, so that batch ids and
    reports do not depend on where the data root is) resolved against `root`."""
    model = params.get("model")
    if isinstance(model, str) and model and not Path(model).is_absolute():
        return {**params, "model": str(Path(root) / model)}
    return params


def split_jobs(specs: list[EpisodeSpec], per_job: int) -> list[list[EpisodeSpec]]:
    """Jobs of at most `per_job` episodes, each of one task (a worker builds one env per job)."""
    jobs: list[list[EpisodeSpec]] = []
    for task in dict.fromkeys(s.task for s in specs):
        mine = [s for s in specs if s.task == task]
        jobs += [mine[i : i + per_job] for i in range(0, len(mine), per_job)]
    return jobs


def failure_reason(exc: BaseException, limit: int = 600) -> str:
    """A worker's exception as type and message: the type alone ("CheckpointError") gives a user nothing to act on."""
    message = str(exc).strip()
    reason = f"{type(exc).__name__}: {message}" if message else type(exc).__name__
    return reason if len(reason) <= limit else reason[: limit - 3] + "..."


def run_batch(
    settings: SteerSettings,
    specs: list[EpisodeSpec],
    store,
    *,
    workers: int = 2,
    per_job: int = 6,
    on_progress: Callable[[str, int, int], None] | None = None,
    shared: bool = False,
) -> tuple[int, list[dict]]:
    """Run `specs`, committing each finished job to `store`. Returns (store version, episode rows);
    `on_progress` gets ("episodes", committed, total) after each commit (see veritas_core.progress).
    `shared`: the jobs go to this process's `shared_pool(workers)`, kept across batches, instead of a pool
    started for this batch and stopped after it."""
    jobs = split_jobs(specs, per_job)
    rows: list[dict] = []
    version = store.version()
    done = 0

    def commit(records) -> None:
        nonlocal version, done
        version = store.append(records, **(settings.meta or {}))
        rows.extend(r.episode for r in records)
        done += len(records)
        if on_progress:
            on_progress("episodes", done, len(specs))

    if workers == 0:
        for job in jobs:
            commit(steer_job(settings, job))
        return version, rows
    failures = []

    def run_in(pool: ProcessPoolExecutor) -> None:
        futures = {pool.submit(steer_job, settings, job): job for job in jobs}
        for future in as_completed(futures):
            try:
                records = future.result()
            except Exception as exc:  # a killed or crashed worker: its job's episodes are lost whole
                failures.append((futures[future], failure_reason(exc)))
                continue
            commit(records)

    if shared:
        pool = shared_pool(workers)
        try:
            run_in(pool)
        except BrokenProcessPool:  # broken before this batch submitted (a worker killed in an earlier one)
            run_in(shared_pool(workers, broken=pool))
    else:
        with spawn_pool(min(workers, len(jobs))) as pool:
            run_in(pool)
    if failures:
        # Each distinct reason once, with the jobs it stopped: a checkpoint that cannot load fails every job alike.
        reasons: dict[str, list[str]] = {}
        for job, reason in failures:
            reasons.setdefault(reason, []).append(f"{job[0].label} (+{len(job) - 1})")
        told = "; ".join(f"{', '.join(labels[:3])}{' ...' if len(labels) > 3 else ''}: {reason}"
                         for reason, labels in list(reasons.items())[:3])  # fmt: skip
        raise BatchError(f"{len(failures)} of {len(jobs)} jobs did not finish: {told}; "
                         f"{done} episodes committed (store version {version})", version, done)  # fmt: skip
    return version, rows
