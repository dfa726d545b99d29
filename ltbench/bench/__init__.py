"""``ltbench bench``: performance figures, each a ratio measured in one run.

The machine is shared and noisy, so every figure that has a target is a
ratio of two things timed back to back (or interleaved) in the same run,
the median over repeats; the machine and the library versions are printed
beside them. Sections (DESIGN 9):

- ``env`` (:mod:`ltbench.bench.env`): per task and observation mode, env
  step against bare ``mj_step`` (target at most 1.3 with state
  observations), gymnasium's ``Ant-v5`` as a reference, rendering per
  camera frame;
- ``policy`` (:mod:`ltbench.bench.policy`): per sequence policy, inference
  latency at context positions 16, 1024 and 8192 (RoboTTT and GDN at most
  1.1 for 8192/16, the KV cache at least 2), and closed-loop speed at
  ``small`` (both RoboTTT commit options);
- ``train`` (:mod:`ltbench.bench.train`): peak memory with truncated and
  full BPTT against context (at most 1.15 for 8192/1024 with TBPTT; full
  BPTT must grow), training throughput per policy (RoboTTT's and GDN's
  at least 0.6 of ``single_step``'s with the same registers), the analytic
  TTT inner gradient against autograd, chunked against recurrent GDN;
- ``sweep`` (:mod:`ltbench.bench.sweep`): episodes per hour with the local
  pool at 1 and 2 workers; vector-env evaluation against one env at a time.

The JSON document has one key per section run plus ``machine`` and
``sizes``; e.g. ``env.<task>.<obs_mode>.overhead_ratio``,
``policy.<name>.latency_ratio_8192_16``,
``train.<name>.tbptt_memory_ratio_8192_1024``,
``train.<name>.full_bptt_memory_ratio_2048_1024`` (ratio names follow the
sizes measured), ``train.<name>.throughput_ratio_to_single_step``. A
benchmark measures; it asserts nothing.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ltbench.core.errors import ConfigError

SECTIONS = ("env", "policy", "train", "sweep")
MEMORY_POLICIES = ("robottt", "gdn", "kv_transformer")
"""The sequence policies whose training memory can be measured."""


@dataclass(frozen=True)
class Sizes:
    """How much each section measures; the defaults are the reported run."""

    steps: int = 300
    """env: control steps per repeat (state observations)."""
    image_steps: int = 30
    """env: control steps per repeat with images (each renders four cameras)."""
    repeats: int = 7
    """Repeats of each paired or interleaved measurement (the median is reported)."""
    render_frames: int = 20
    positions: tuple[int, ...] = (16, 1024, 8192)
    """policy: context positions of the latency figures."""
    latency_repeats: int | None = None
    """policy: timed steps per position and round (None: each helper's own)."""
    rollout_steps: int = 60
    """policy: closed-loop steps per policy and commit option."""
    tbptt_contexts: tuple[int, int] = (1024, 8192)
    full_bptt_contexts: tuple[int, int] = (1024, 2048)
    segment: int = 64
    """train: the truncated-BPTT segment, fixed across contexts."""
    memory_policies: tuple[str, ...] = ("robottt", "gdn")
    """train: the policies whose peak memory is measured (four processes each)."""
    train_steps: int = 5
    """train: timed training steps per policy."""
    sweep_episodes: int = 16
    """sweep: episodes of each local-pool run."""
    vector_episodes: int = 8
    """sweep: episodes of each evaluation (one env at a time, then a vector env)."""
    num_envs: int = 8
    """sweep: environments of the vector env."""
    env_threads: int = 2
    """sweep: threads that step the vector env's environments (the threaded run)."""
    vector_repeats: int = 3
    """sweep: interleaved repeats of the three evaluations."""

    def __post_init__(self) -> None:
        counts = {k: v for k, v in asdict(self).items() if isinstance(v, int)}
        bad = {k: v for k, v in counts.items() if v < 1}
        if bad:
            raise ConfigError(f"bench sizes must be >= 1; got {bad}")
        for name in ("positions", "tbptt_contexts", "full_bptt_contexts"):
            values = getattr(self, name)
            if len(values) < 2 or list(values) != sorted(set(values)) or values[0] < 1:
                raise ConfigError(f"Got {values} for `{name}`; need at least two positive "
                                  "sizes in increasing order")
        unknown = sorted(set(self.memory_policies) - set(MEMORY_POLICIES))
        if unknown:
            raise ConfigError(f"Got {unknown} in `memory_policies`; valid: {list(MEMORY_POLICIES)}")
        if self.segment > self.tbptt_contexts[0]:
            raise ConfigError(f"Got {self.segment} for `segment` and {self.tbptt_contexts[0]} "
                              "for the first TBPTT context; need segment <= context")


def machine() -> dict[str, str]:
    import gymnasium
    import mujoco
    import numpy as np
    import torch

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpus": str(len(os.sched_getaffinity(0))),
        "load_1min": f"{os.getloadavg()[0]:.2f}",
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "torch_threads": str(torch.get_num_threads()),
    }


def run(sections: Sequence[str], sizes: Sizes, tasks: Sequence[str],
        obs_modes: Sequence[str], log: Callable[[str], None] = lambda _: None,
        ) -> dict[str, Any]:
    """Run the named sections; returns the JSON document."""
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"unknown bench sections {unknown}; valid: {list(SECTIONS)}")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # threads waiting on each other on a shared machine: noise
    try:
        doc: dict[str, Any] = {"machine": machine(), "sizes": asdict(sizes), "seconds": {}}
        for section in sections:
            t0 = time.perf_counter()
            _run_section(doc, section, sizes, tasks, obs_modes, log)
            doc["seconds"][section] = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    doc["machine"]["load_1min_after"] = f"{os.getloadavg()[0]:.2f}"
    return doc


def _run_section(doc: dict[str, Any], section: str, sizes: Sizes, tasks: Sequence[str],
                 obs_modes: Sequence[str], log: Callable[[str], None]) -> None:
    if section == "env":
        from ltbench.bench.env import bench_env

        doc.update(bench_env(tasks, obs_modes, sizes.steps, sizes.repeats, sizes.image_steps,
                             sizes.render_frames, log))
    elif section == "policy":
        from ltbench.bench.policy import bench_policy

        doc["policy"] = bench_policy(sizes.positions, sizes.rollout_steps,
                                     sizes.latency_repeats, log)
    elif section == "train":
        from ltbench.bench.train import bench_train

        doc["train"] = bench_train(sizes.tbptt_contexts, sizes.full_bptt_contexts,
                                   sizes.segment, sizes.train_steps, sizes.repeats,
                                   sizes.memory_policies, log)
    else:
        from ltbench.bench.sweep import bench_sweep

        doc["sweep"] = bench_sweep(sizes.sweep_episodes, sizes.vector_episodes, sizes.num_envs,
                                   sizes.env_threads, sizes.vector_repeats, log)


def _met(flag: bool | None) -> str:
    return "-" if flag is None else ("met" if flag else "MISSED")


def summary(doc: dict[str, Any]) -> str:
    """The document as the tables ``ltbench bench`` prints."""
    lines: list[str] = []
    for section, lines_of in (("env", _env_lines), ("policy", _policy_lines),
                              ("train", _train_lines), ("sweep", _sweep_lines)):
        if section in doc:
            lines += [*lines_of(doc), ""]
    lines.append(" ".join(f"{k}={v}" for k, v in doc["machine"].items()))
    return "\n".join(lines)


def _env_lines(doc: dict[str, Any]) -> list[str]:
    lines = [f"{'task':<14} {'obs_mode':<11} {'env ms':>7} {'bare ms':>8} {'ratio':>6}  target"]
    rows = [(t, m, r) for t, per in doc["env"].items() for m, r in per.items()]
    rows += [(f"{t} (gym)", "-", r) for t, r in doc["env_reference"].items()]
    for task, mode, r in rows:
        target = "-"
        if r.get("target"):
            target = f"<= {r['target']} and Ant-v5's {r['ant_v5_ratio']:.2f}: {_met(r['met'])}"
        lines.append(f"{task:<14} {mode:<11} {r['env_step_ms']:>7.3f} "
                     f"{r['bare_step_ms']:>8.3f} {r['overhead_ratio']:>6.2f}  {target}")
    for task, r in doc["render"].items():
        sizes = ", ".join(f"{k} {v['mean_ms_per_frame']:.2f} ms"
                          for k, v in r.items() if isinstance(v, dict))
        lines.append(f"render {task}, per camera frame: {sizes}")
    return lines


def _policy_lines(doc: dict[str, Any]) -> list[str]:
    lines = []
    for name, r in doc["policy"].items():
        ms = " / ".join(f"{v:.3f}" for v in r["latency_ms"].values())
        ratios = ", ".join(f"{k.removeprefix('latency_ratio_')} {v:.2f}"
                           for k, v in r.items() if k.startswith("latency_ratio_"))
        lines.append(f"policy {name:<15} latency ms {ms} at {','.join(r['latency_ms'])}; "
                     f"ratio {ratios}; target {r['target']} {_met(r['met'])}")
        for commit, c in r["closed_loop"].items():
            lines.append(f"  closed loop ({c['preset']}, commit {commit}): act "
                         f"{c['act_ms']:.1f} ms, real-time factor {c['real_time_factor']:.2f}")
    return lines


def _train_lines(doc: dict[str, Any]) -> list[str]:
    lines = []
    for name, r in doc["train"].items():
        parts = [f"{key.replace('_memory_ratio_', ' memory ')} {value:.2f}"
                 for key, value in r.items() if "_memory_ratio_" in key]
        if "tbptt_met" in r:
            parts.append(f"tbptt target {r['tbptt_target']} {_met(r['tbptt_met'])}")
        if "throughput" in r:
            parts.append(f"{r['throughput']['timesteps_per_s']:.0f} timesteps/s")
        if "throughput_ratio_to_single_step" in r:
            vs = r["throughput_vs_single_step"]
            parts.append(f"throughput/single_step's {r['throughput_ratio_to_single_step']:.2f} "
                         f"(target {vs['target']} {_met(vs['met'])})")
        if "inner_gradient" in r:
            parts.append(f"inner gradient autograd/analytic {r['inner_gradient']['ratio']:.2f}")
        if "chunked_vs_recurrent" in r:
            parts.append(f"recurrent/chunked {r['chunked_vs_recurrent']['speedup']:.1f}")
        lines.append(f"train {name:<15} " + ", ".join(parts))
    return lines


def _sweep_lines(doc: dict[str, Any]) -> list[str]:
    pool, vec = doc["sweep"]["local_pool"], doc["sweep"]["vector_eval"]
    return [f"sweep local pool: {pool['workers_1']['episodes_per_hour']:.0f} episodes/h "
            f"with 1 worker, {pool['workers_2']['episodes_per_hour']:.0f} with 2 "
            f"(x{pool['speedup_2_1']:.2f})",
            f"vector eval ({vec['num_envs']} envs): {vec['vector_s']:.1f} s against "
            f"{vec['one_at_a_time_s']:.1f} s one at a time (x{vec['speedup']:.2f}); "
            f"stepped in {vec['env_threads']} threads {vec['vector_threaded_s']:.1f} s "
            f"(x{vec['speedup_threaded']:.2f}"
            + (f", target {doc['sweep']['vector_speedup_8_target']} "
               f"{_met(doc['sweep']['vector_speedup_8_met'])})"
               if "vector_speedup_8" in doc["sweep"] else ")")]
