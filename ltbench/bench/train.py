"""``ltbench bench train``: memory against context, throughput, and the two fast paths.

- Memory: peak resident memory of one training batch of the ``tiny`` model
  (:func:`ltbench.bench.memory.peak_training_memory`, each case in a fresh
  process) at 1024 and 8192 timesteps with a fixed truncated-BPTT segment
  (constant-memory layers: at most 1.15), and with full BPTT at 1024 and
  2048 (the graph of the whole sequence: it must grow).
- Throughput: timesteps per second of one training step (loss, backward,
  AdamW), per learned policy at ``tiny``, on random batches shaped as the
  loader's (one thread); and RoboTTT's and GDN's against ``single_step``
  with the same registers (4 at tiny), their steps interleaved, as
  ``throughput_ratio_to_single_step`` (target at least 0.6).
- Fast paths: every registered policy whose plugin offers
  ``bench_fast_paths(repeats) -> {name: figures}`` beside its factory
  (:func:`ltbench.core.registry.policy_hook`) reports them under its name:
  RoboTTT's analytic inner gradient against autograd, and GDN's chunked rule
  against the recurrent reference, forward and backward through one layer.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

TBPTT_TARGET = 1.15
"""Peak-memory ratio target, long context over short, with a fixed TBPTT segment."""
CONSTANT_MEMORY = ("robottt", "gdn")
"""The policies whose memory the TBPTT target applies to."""
THROUGHPUT_POLICIES = ("single_step", "history", "oracle_stage", "gdn", "kv_transformer",
                       "robottt")
RATIO_POLICIES = ("gdn", "robottt")
"""The policies whose throughput is a ratio to ``single_step`` with their registers."""
THROUGHPUT_TARGET = 0.6
"""Throughput ratio target, a sequence policy's over ``single_step``'s."""


def memory(policies: Sequence[str], tbptt: Sequence[int], full: Sequence[int], segment: int,
           batch: int = 2, workers: int = 2) -> dict[str, dict[str, Any]]:
    """Per policy, peak training memory at the ``tbptt`` contexts (segment
    ``segment``) and the ``full`` contexts (full BPTT), and the ratios last
    / first. Each case is its own process (``workers`` at a time: resident
    memory is per process, so running side by side changes no figure)."""
    from concurrent.futures import ThreadPoolExecutor

    from ltbench.bench.memory import peak_training_memory

    cases = [(p, c, segment) for p in policies for c in tbptt]
    cases += [(p, c, 0) for p in policies for c in full]

    def one(case: tuple[str, int, int]) -> float:
        policy, context, seg = case
        return float(peak_training_memory([(context, seg)], batch=batch, policy=policy)[0][
            "peak_mib"])

    with ThreadPoolExecutor(max_workers=workers) as pool:
        mib = dict(zip(cases, pool.map(one, cases), strict=True))
    t_lo, t_hi, f_lo, f_hi = tbptt[0], tbptt[-1], full[0], full[-1]
    out: dict[str, dict[str, Any]] = {}
    for p in policies:
        tbptt_ratio = mib[(p, t_hi, segment)] / mib[(p, t_lo, segment)]
        full_ratio = mib[(p, f_hi, 0)] / mib[(p, f_lo, 0)]
        out[p] = {
            "tbptt_memory_mib": {str(c): mib[(p, c, segment)] for c in tbptt},
            f"tbptt_memory_ratio_{t_hi}_{t_lo}": tbptt_ratio,
            "full_bptt_memory_mib": {str(c): mib[(p, c, 0)] for c in full},
            f"full_bptt_memory_ratio_{f_hi}_{f_lo}": full_ratio,
            "segment": segment, "batch": batch, "model": "tiny",
            "full_bptt_grows": full_ratio > 1.0,
        }
        if p in CONSTANT_MEMORY:
            out[p]["tbptt_target"] = f"<= {TBPTT_TARGET}"
            out[p]["tbptt_met"] = tbptt_ratio <= TBPTT_TARGET
    return out


def _training_step(policy: str, batch: int, timesteps: int, seed: int,
                   registers: int | None = None) -> Callable[[], None]:
    """One training step (loss, backward, AdamW) of a policy at ``tiny`` on a
    random batch shaped as the loader's; ``registers`` overrides the preset's
    (``single_step`` has none)."""
    import torch

    import ltbench
    from ltbench.bench.memory import fake_batch
    from ltbench.core.policy import make_policy
    from ltbench.core.presets import preset
    from ltbench.learning.learned import LearnedPolicy
    from ltbench.learning.pipeline import model_overrides
    from ltbench.learning.train import TrainConfig, sequence_loss

    p = preset("tiny")
    obs_mode = "privileged" if policy == "oracle_stage" else "state"
    env = ltbench.make("Relay-v0", control_hz=p.control_hz, obs_mode=obs_mode)
    overrides = model_overrides(p, policy)
    if registers is not None:
        overrides["registers"] = registers
    learned = make_policy(policy, env, seed=seed, model=overrides)
    env.close()
    assert isinstance(learned, LearnedPolicy)
    model = learned.model
    model.train()
    data = fake_batch(model.cfg, batch, timesteps, seed)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    cfg, gen = TrainConfig(), torch.Generator().manual_seed(seed)

    def step() -> None:
        sequence_loss(model, data, cfg, gen)
        opt.step()
        opt.zero_grad(set_to_none=True)

    return step


def throughput(policy: str, steps: int, batch: int = 4, timesteps: int = 64,
               seed: int = 0) -> dict[str, Any]:
    """Timesteps per second of a full training step (median of ``steps``)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        step = _training_step(policy, batch, timesteps, seed)
        times = []
        for i in range(steps + 1):  # the first step warms up
            t0 = time.perf_counter()
            step()
            if i:
                times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    step_s = statistics.median(times)
    return {"timesteps_per_s": batch * timesteps / step_s, "step_ms": 1e3 * step_s,
            "batch": batch, "timesteps": timesteps, "steps": steps, "threads": 1}


def throughput_ratios(rounds: int, policies: Sequence[str] = RATIO_POLICIES, batch: int = 4,
                      timesteps: int = 64, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per policy, its training throughput over ``single_step``'s with the same
    registers (the preset's), one thread: a step of each model in turn,
    ``rounds`` rounds after a warm-up one, each step timed in process CPU
    time (the machine is shared: CPU time is what the code costs, wall time
    what the neighbours leave); the ratio is the median over rounds of the
    reference's step time over the policy's."""
    import torch

    from ltbench.core.presets import preset

    registers = preset("tiny").registers
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        steps = {"single_step": _training_step("single_step", batch, timesteps, seed, registers)}
        steps.update({p: _training_step(p, batch, timesteps, seed) for p in policies})
        times: dict[str, list[float]] = {name: [] for name in steps}
        for r in range(rounds + 1):
            for name, step in steps.items():
                t0 = time.process_time()
                step()
                if r:
                    times[name].append(time.process_time() - t0)
    finally:
        torch.set_num_threads(threads)
    ref = times["single_step"]
    out = {}
    for p in policies:
        ratio = statistics.median(a / b for a, b in zip(ref, times[p], strict=True))
        out[p] = {"throughput_ratio_to_single_step": ratio,
                  "throughput_vs_single_step": {
                      "step_ms": 1e3 * statistics.median(times[p]),
                      "single_step_ms": 1e3 * statistics.median(ref),
                      "registers": registers, "rounds": rounds, "batch": batch,
                      "timesteps": timesteps, "threads": 1, "clock": "process CPU time",
                      "target": f">= {THROUGHPUT_TARGET}", "met": ratio >= THROUGHPUT_TARGET}}
    return out


def bench_train(tbptt: Sequence[int], full: Sequence[int], segment: int, steps: int,
                repeats: int, memory_policies: Sequence[str] = CONSTANT_MEMORY,
                log: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """The ``train`` section, per policy (the fast paths under their policy)."""
    from ltbench.core.registry import policy_entry_points, policy_hook

    out: dict[str, Any] = {name: {} for name in (*THROUGHPUT_POLICIES, *memory_policies)}
    log(f"train: peak memory of {', '.join(memory_policies)}")
    for name, figures in memory(memory_policies, tbptt, full, segment).items():
        out[name].update(figures)
    for name in THROUGHPUT_POLICIES:
        log(f"train: {name} throughput")
        out[name]["throughput"] = throughput(name, steps)
    log(f"train: {', '.join(RATIO_POLICIES)} throughput against single_step, interleaved")
    for name, figures in throughput_ratios(repeats).items():
        out[name].update(figures)
    for name in policy_entry_points():
        fast_paths = policy_hook(name, "bench_fast_paths")
        if fast_paths is not None:
            log(f"train: {name} fast paths")
            out.setdefault(name, {}).update(fast_paths(repeats))
    return out
