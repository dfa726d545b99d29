"""``ltbench bench policy``: inference latency against context, and closed-loop speed.

Latency: each sequence policy's temporal layer alone, one timestep (batch
1) from its state after 16, 1024 and 8192 timesteps (positions interleaved
in rounds, medians). One harness, :func:`step_latency`, serves every
temporal layer alike: the policy comes from the registry at the ``tiny``
preset, its first block's layer is filled to each position by running it
over random timesteps (or, for a layer whose step cost depends only on how
much it holds, by its own ``filled_state(batch, steps)``: the KV cache), and
one more timestep is timed. A constant-memory layer should not slow down
(RoboTTT and GDN: at most 1.1 for 8192/16); the KV-cache reference, in the
same run, must (at least 2), which shows the measurement can see growth.

Closed loop: the whole policy at the ``small`` preset (untrained: the cost
does not depend on the weights) acting on Relay at the preset's control
rate, environment and policy together: the real-time factor is simulated
seconds per wall second, beside the median ``act`` latency. RoboTTT runs
with every commit option of :data:`ltbench.core.types.COMMITS` (``clean`` spends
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


FILL_SEGMENT = 256
"""Timesteps per forward pass while a layer's state is filled to a position."""


def temporal_layer(name: str, max_context: int) -> tuple[Any, int, int]:
    """The first temporal layer of the registered sequence policy ``name`` at
    the ``tiny`` preset (a KV cache sized to hold ``max_context``), with its
    tokens per timestep and its width."""
    from ltbench.core.errors import ConfigError
    from ltbench.core.policy import make_policy
    from ltbench.core.presets import preset
    from ltbench.learning.learned import LearnedPolicy
    from ltbench.learning.pipeline import model_overrides

    learned = make_policy(name, None, seed=0, model=model_overrides(preset("tiny"), name),
                          max_context=max_context)
    model = learned.model if isinstance(learned, LearnedPolicy) else None
    layers: list[Any] = ([b.temporal for b in model.blocks if b.temporal is not None]
                         if model is not None else [])
    if model is None or not layers:
        raise ConfigError(f"policy {name!r} has no temporal layer to time")
    return layers[0].eval(), model.cfg.tokens_per_timestep, model.cfg.d_model


def state_numel(state: Any) -> int:
    """Elements in a temporal state (a tensor, or a mapping or sequence of them)."""
    if isinstance(state, dict):
        return sum(state_numel(v) for v in state.values())
    if isinstance(state, list | tuple):
        return sum(state_numel(v) for v in state)
    return int(state.numel()) if hasattr(state, "numel") else 0


def step_latency(name: str, positions: Sequence[int] = (16, 1024, 8192), repeats: int = 30,
                 rounds: int = 5, seed: int = 0) -> dict[str, Any]:
    """Per-step inference latency of ``name``'s temporal layer alone at each
    context position: its state filled to the position, then one timestep
    (T = 1, batch 1) timed against it, as a denoising pass reads the state.
    The positions take turns in ``rounds`` rounds of ``repeats`` timings
    each (after one warm-up call), so a drifting machine load hits them
    alike; each figure is the median in milliseconds."""
    import torch

    pos = tuple(sorted(positions))
    torch.manual_seed(seed)
    layer, tokens, d = temporal_layer(name, pos[-1] + 1)
    x1 = torch.randn(1, 1, tokens, d)
    no_start = torch.zeros(1, 1, dtype=torch.bool)
    states: dict[int, Any] = {}
    with torch.inference_mode():
        filled_state = getattr(layer, "filled_state", None)
        state, filled = layer.initial_state(1, "cpu"), 0
        for p in pos:
            if filled_state is not None:
                states[p] = filled_state(1, p)
                continue
            while filled < p:
                n = min(FILL_SEGMENT, p - filled)
                start = torch.zeros(1, n, dtype=torch.bool)
                start[0, 0] = filled == 0
                _, state = layer(torch.randn(1, n, tokens, d), state, start)
                filled += n
            states[p] = state
        times: dict[int, list[float]] = {p: [] for p in pos}
        for _ in range(rounds):
            for p in pos:
                layer(x1, states[p], no_start)  # warm-up
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    layer(x1, states[p], no_start)
                    times[p].append(time.perf_counter() - t0)
    return {"latency_ms": {str(p): 1e3 * statistics.median(v) for p, v in times.items()},
            "state_numel": {str(p): state_numel(states[p]) for p in pos},
            "tokens": tokens, "d_model": d, "repeats": repeats, "rounds": rounds,
            "threads": torch.get_num_threads()}


def layer_latency(name: str, positions: Sequence[int], repeats: int | None = None,
                  ) -> dict[str, Any]:
    """One sequence policy's layer latency at ``positions`` (:func:`step_latency`):
    ``latency_ms`` per position, ``latency_ratio_<p>_<first>`` per later
    position, and the target on the last one."""
    pos = tuple(sorted(positions))
    out = step_latency(name, pos, repeats=repeats, rounds=3) if repeats else step_latency(
        name, pos)
    ms, lo = out["latency_ms"], str(pos[0])
    for p in pos[1:]:
        out[f"latency_ratio_{p}_{lo}"] = ms[str(p)] / ms[lo]
    if name in LATENCY_TARGETS:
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
    from ltbench.core.policy import batch_obs, make_policy
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import model_overrides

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
    from ltbench.core.types import COMMITS
    from ltbench.learning.model import DEFAULT_COMMIT

    out: dict[str, Any] = {}
    for name in LATENCY_TARGETS:
        log(f"policy: {name} latency")
        out[name] = layer_latency(name, positions, repeats)
        out[name]["closed_loop"] = {}
        for commit in COMMITS if name in EVERY_COMMIT else (DEFAULT_COMMIT,):
            log(f"policy: {name} closed loop (commit {commit})")
            out[name]["closed_loop"][commit] = closed_loop(name, rollout_steps, commit)
    return out
