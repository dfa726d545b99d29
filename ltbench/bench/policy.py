"""``ltbench bench policy``: inference latency against context, and closed-loop speed.

Latency: each sequence policy's temporal layer alone, one timestep (batch
1) from its state after 16, 1024 and 8192 timesteps, through the layer's
own ``step_latency`` (positions interleaved in rounds, medians). A
constant-memory layer should not slow down (RoboTTT and GDN: at most 1.1 for
8192/16); the KV-cache reference, in the same run, must (at least 2), which
shows the measurement can see growth.

Closed loop: the whole policy at the ``small`` preset (untrained: the cost
does not depend on the weights) acting on Relay at the preset's control
rate, environment and policy together: the real-time factor is simulated
seconds per wall second, beside the median ``act`` latency. RoboTTT runs
with every commit option of :data:`ltbench.model.COMMITS` (``clean`` spends
one more pass per step), the other policies with the default.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

LATENCY_TARGETS: dict[str, tuple[str, float]] = {
    "robottt": ("<=", 1.1),
    "gdn": ("<=", 1.1),
    "kv_transformer": (">=", 2.0),
}
"""Per sequence policy, the bound on its latency ratio (last / first position)."""
EVERY_COMMIT = ("robottt",)
"""The policies whose closed loop runs with every commit option."""


def layer_latency(name: str, positions: Sequence[int], repeats: int | None = None,
                  ) -> dict[str, Any]:
    """One sequence policy's layer latency at ``positions``, in one shape:
    ``latency_ms`` per position, ``latency_ratio_<p>_<first>`` per later
    position, and the target on the last one."""
    from baselines import gdn, kv_transformer
    from robottt import ttt

    pos = tuple(sorted(positions))
    if name == "robottt":
        r = ttt.step_latency(pos, repeats=repeats) if repeats else ttt.step_latency(pos)
        ms = {str(p): v for p, v in r["ms"].items()}
        numel = {str(p): v for p, v in r["state_numel"].items()}
    elif name in ("gdn", "kv_transformer"):
        module = gdn if name == "gdn" else kv_transformer
        r = (module.step_latency(pos, repeats=repeats, rounds=3) if repeats
             else module.step_latency(pos))
        ms, numel = r["latency_ms"], r["state_numel"]
    else:
        raise ValueError(f"no latency helper for {name!r}; have {sorted(LATENCY_TARGETS)}")
    lo = str(pos[0])
    out: dict[str, Any] = {"latency_ms": ms, "state_numel": numel}
    for p in pos[1:]:
        out[f"latency_ratio_{p}_{lo}"] = ms[str(p)] / ms[lo]
    op, bound = LATENCY_TARGETS[name]
    last = out[f"latency_ratio_{pos[-1]}_{lo}"]
    out["target"] = f"{op} {bound}"
    out["met"] = last <= bound if op == "<=" else last >= bound
    return out


def closed_loop(name: str, steps: int, commit: str, task: str = "Relay-v0",
                preset_name: str = "small", seed: int = 0) -> dict[str, Any]:
    """Real-time factor and median act latency of a closed-loop rollout."""
    import torch

    import ltbench
    from ltbench.experiment import model_overrides
    from ltbench.policy import batch_obs, make_policy
    from ltbench.presets import preset

    p = preset(preset_name)
    env = ltbench.make(task, control_hz=p.control_hz)
    policy = make_policy(name, env, seed=seed, model=model_overrides(p, name), commit=commit)
    acts = []
    try:
        with torch.inference_mode():
            obs, _ = env.reset(seed=seed)
            policy.reset()
            t0 = time.perf_counter()
            for _ in range(steps):
                ta = time.perf_counter()
                action = policy.act(batch_obs(obs))[0]
                acts.append(time.perf_counter() - ta)
                obs, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    obs, _ = env.reset(seed=seed)
                    policy.reset()
            wall = time.perf_counter() - t0
    finally:
        env.close()
    return {"real_time_factor": steps / p.control_hz / wall,
            "act_ms": 1e3 * statistics.median(acts), "steps": steps, "task": task,
            "preset": preset_name, "control_hz": p.control_hz, "commit": commit,
            "threads": torch.get_num_threads()}


def bench_policy(positions: Sequence[int], rollout_steps: int, repeats: int | None = None,
                 log: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """The ``policy`` section: per sequence policy, latency and closed loop."""
    from ltbench.model import COMMITS, DEFAULT_COMMIT

    out: dict[str, Any] = {}
    for name in LATENCY_TARGETS:
        log(f"policy: {name} latency")
        out[name] = layer_latency(name, positions, repeats)
        out[name]["closed_loop"] = {}
        for commit in COMMITS if name in EVERY_COMMIT else (DEFAULT_COMMIT,):
            log(f"policy: {name} closed loop (commit {commit})")
            out[name]["closed_loop"][commit] = closed_loop(name, rollout_steps, commit)
    return out
