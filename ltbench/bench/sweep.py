"""``ltbench bench sweep``: sweep throughput and batched evaluation.

- The local pool (:func:`ltbench.experiments.sweep.run.run_sweep`, backend ``local``) playing
  the same sweep (the scripted expert on Relay under several labels, one
  job per label) with 1 worker and then 2: episodes per hour of wall time,
  start-up of the worker processes included, and their ratio.
- :func:`ltbench.evaluation.vector.run_episodes_vector` against
  :func:`ltbench.evaluation.rollout.run_episodes` (one environment at a time): the same
  episodes of an untrained ``single_step`` policy at ``tiny``, wall time
  of each and their ratio, with the vector env's environments stepped in
  the calling thread and then in ``env_threads`` threads
  (:class:`ltbench.evaluation.vector.ThreadedVectorEnv`), the three
  interleaved over repeats (the median of each repeat's ratio).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from typing import Any

VECTOR_TARGET = 2.5
"""8 episodes on 8 environments at least this many times as fast as one at a time."""
POOL_LABELS = 4
"""Labels (so jobs) of the pool's sweep, at most: enough to keep 2 workers busy."""


def pool_throughput(workers: int, episodes: int, task: str = "Relay-v0") -> dict[str, Any]:
    """Episodes per hour of a fresh local-pool sweep with ``workers``."""
    from ltbench.experiments.sweep.run import run_sweep
    from ltbench.experiments.sweep.spec import spec_from_mapping

    labels = min(POOL_LABELS, episodes)
    spec, _ = spec_from_mapping({
        "policies": [f"expert_{i}" for i in range(labels)], "tasks": [task],
        "episodes": episodes // labels, "preset": "tiny",
        "variants": {f"expert_{i}": {"policy": "expert"} for i in range(labels)},
    })
    with tempfile.TemporaryDirectory(prefix="ltbench-bench-") as tmp:
        result = run_sweep(spec, f"{tmp}/out", backend="local", workers=workers,
                           cache=f"{tmp}/cache", progress=False)
    if result.failed:
        raise RuntimeError(f"bench sweep: cells failed: {result.failed}")
    return {"episodes": result.episodes, "wall_s": result.wall_s,
            "episodes_per_hour": 3600.0 * result.episodes / result.wall_s,
            "workers": workers, "jobs": labels}


def vector_eval(episodes: int, num_envs: int, env_threads: int, repeats: int = 3,
                policy: str = "single_step", task: str = "Relay-v0",
                seed: int = 0) -> dict[str, Any]:
    """Wall time of the same episodes one at a time, in a vector env, and in
    a vector env whose environments step in ``env_threads`` threads,
    interleaved ``repeats`` times: the medians, and the medians of each
    repeat's speedups."""
    from ltbench.core.presets import preset
    from ltbench.evaluation.rollout import run_episodes
    from ltbench.evaluation.vector import run_episodes_vector
    from ltbench.learning.pipeline import model_overrides

    p = preset("tiny")
    kwargs: dict[str, Any] = {
        "seed": seed, "episodes": episodes, "env_kwargs": {"control_hz": p.control_hz},
        "policy_kwargs": {"model": model_overrides(p, policy)},
    }
    runs: dict[str, Callable[[], list[Any]]] = {
        "one_at_a_time": lambda: list(run_episodes(task, policy, **kwargs)),
        "vector": lambda: list(run_episodes_vector(task, policy, num_envs=num_envs, **kwargs)),
        "vector_threaded": lambda: list(run_episodes_vector(
            task, policy, num_envs=num_envs, env_threads=env_threads, **kwargs)),
    }
    walls: dict[str, list[float]] = {name: [] for name in runs}
    steps: list[int] = []
    for _ in range(repeats):
        for name, play in runs.items():
            t0 = time.perf_counter()
            results = play()
            walls[name].append(time.perf_counter() - t0)
            if not steps:
                steps = [r.steps for r in results]
            elif [r.steps for r in results] != steps:
                raise RuntimeError(f"bench sweep: {name} played other episodes than "
                                   "one at a time")
    one = walls["one_at_a_time"]
    return {"one_at_a_time_s": statistics.median(one),
            "vector_s": statistics.median(walls["vector"]),
            "vector_threaded_s": statistics.median(walls["vector_threaded"]),
            "speedup": statistics.median(
                [a / b for a, b in zip(one, walls["vector"], strict=True)]),
            "speedup_threaded": statistics.median(
                [a / b for a, b in zip(one, walls["vector_threaded"], strict=True)]),
            "episodes": episodes, "num_envs": num_envs, "env_threads": env_threads,
            "repeats": repeats, "steps": sum(steps), "policy": policy, "preset": "tiny",
            "task": task}


def bench_sweep(episodes: int, vector_episodes: int, num_envs: int, env_threads: int,
                repeats: int = 3, log: Callable[[str], None] = lambda _: None,
                ) -> dict[str, Any]:
    """The ``sweep`` section. With 8 episodes on 8 environments (the default
    sizes) it also gives ``vector_speedup_8``, the threaded vector env's
    speedup over one env at a time, against ``VECTOR_TARGET``."""
    out: dict[str, Any] = {"local_pool": {}}
    for workers in (1, 2):
        log(f"sweep: local pool, {workers} worker(s)")
        out["local_pool"][f"workers_{workers}"] = pool_throughput(workers, episodes)
    pool = out["local_pool"]
    pool["speedup_2_1"] = (pool["workers_2"]["episodes_per_hour"]
                           / pool["workers_1"]["episodes_per_hour"])
    log("sweep: vector-env evaluation")
    vec = out["vector_eval"] = vector_eval(vector_episodes, num_envs, env_threads, repeats)
    if vector_episodes == num_envs == 8:
        out["vector_speedup_8"] = vec["speedup_threaded"]
        out["vector_speedup_8_target"] = VECTOR_TARGET
        out["vector_speedup_8_met"] = vec["speedup_threaded"] >= VECTOR_TARGET
    return out
