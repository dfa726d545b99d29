"""Expert-prefix episodes (``ltbench eval --expert-prefix``) on Relay at 5 Hz.

The takeovers are the probe's closed-loop trials: the start of ``tap_b``
and of ``press_button``, the two stages whose first move is the aliased rise
from pad A. The synthetic :class:`BeliefPolicy` drives as Relay's expert
would if the stage were the one it believes; where the belief comes from is
what the tests vary: the privileged ``stage`` (an oracle), the stage
increments it has itself observed since its reset (memory: it is right at
the takeover only if it saw the prefix), or the other branch of the aliased
pair (a memoryless policy at the rise from pad A can only guess, and this
one always guesses wrong).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ltbench
from ltbench.cli import main as cli
from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import Policy
from ltbench.core.results import COLUMNS, append_rows, read_rows
from ltbench.core.types import BoolMask, ObsBatch, PolicyMetadata
from ltbench.envs.relay import EVENTS
from ltbench.evaluation import decisions, takeover
from ltbench.evaluation.rollout import episode_row
from ltbench.evaluation.vector import run_prefix_episodes

TASK = "ltbench/Relay-v0"
HZ = 5
SEEDS = range(1_000_000, 1_000_003)
ENV = {"control_hz": HZ}
SCORE_AFTER = {"tap_b": 0.5, "press_button": 1.0}
"""Relay's score once the stage taken over is completed."""
OTHER_BRANCH = {1: 3, 3: 1}
"""tap_b <-> press_button: the two sides of the rise from pad A."""


class BeliefPolicy(Policy):
    """Relay's expert, steered by the stage the policy believes it is in."""

    def __init__(self, envs: Any, belief: str) -> None:
        super().__init__(envs.num_envs)
        self.envs, self.belief = envs, belief
        self.metadata = PolicyMetadata(name=f"belief_{belief}")
        self.seen: list[list[dict[str, np.ndarray]]] = [[] for _ in range(self.num_envs)]
        self.increments = [0] * self.num_envs

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        for i in map(int, np.flatnonzero(mask)):
            self.seen[i], self.increments[i] = [], 0

    def act(self, obs: ObsBatch) -> np.ndarray:
        out = []
        for i in range(self.num_envs):
            stage = int(obs["stage"][i])
            if self.seen[i]:
                self.increments[i] += stage - int(self.seen[i][-1]["stage"])
            self.seen[i].append({k: np.array(v[i]) for k, v in obs.items() if k != "instruction"})
            believed = {"stage": stage, "memory": self.increments[i],
                        "other_branch": OTHER_BRANCH.get(stage, stage)}[self.belief]
            out.append(self._expert_as_if(i, believed))
        return np.stack(out)

    def _expert_as_if(self, i: int, stage: int) -> np.ndarray:
        state = self.envs.envs[i].unwrapped.task_state
        done = state.done
        state.done = list(EVENTS[:stage])
        try:
            action = self.envs.envs[i].unwrapped.expert_action()
        finally:
            state.done = done
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def belief(kind: str) -> Any:
    return lambda envs, n: BeliefPolicy(envs, kind)


@pytest.fixture(scope="module")
def probe_set() -> decisions.ProbeSet:
    return decisions.ProbeSet.collect(TASK, SEEDS, control_hz=HZ)


@pytest.fixture(scope="module")
def plan(probe_set: decisions.ProbeSet) -> list[takeover.Takeover]:
    return takeover.takeover_plan(probe_set)


def _run(policy: Any, plan: Sequence[takeover.Takeover], **kwargs: Any) -> list[Any]:
    kwargs.setdefault("num_envs", 3)
    return list(run_prefix_episodes(TASK, policy, plan, obs_mode="privileged",
                                    env_kwargs=ENV, **kwargs))


def test_the_policy_takes_over_after_the_event_and_before_the_decision(
        probe_set: decisions.ProbeSet, plan: list[takeover.Takeover]) -> None:
    assert [(t.seed, t.stage_name) for t in plan] == [
        (s, stage) for s in SEEDS for stage in ("tap_b", "press_button")]
    assert [(t.seed, t.stage) for t in plan] == [
        (probe_set.episodes[ep].seed, stage) for ep, stage in takeover.decision_stages(probe_set)]
    for t in plan:
        assert t.decision is not None and t.distance is not None
        # the tap on A that starts the stage is after the first observation that
        # tells the branches apart, and the rise it decides comes after it
        assert t.decision - t.distance < t.step <= t.decision


def test_the_expert_completes_every_prefix_episode(plan: list[takeover.Takeover]) -> None:
    results = _run("expert", plan)
    assert [(r.seed, r.extra["takeover_stage"]) for r in results] == [
        (t.seed, t.stage_name) for t in plan]
    assert [r.extra["takeover_step"] for r in results] == [t.step for t in plan]
    assert all(r.extra["prefix"] == "expert" and r.extra["takeover_completed"] for r in results)
    assert {r.extra["takeover_outcome"] for r in results} == {"completed"}
    assert [r.score for r in results] == [SCORE_AFTER[t.stage_name] for t in plan]
    # the horizon is the stage: the tap on B ends the tap_b episodes
    assert [r.stages[-1] for r in results] == ["tap_a_again", "done"] * len(SEEDS)
    one_env = _run("expert", plan, num_envs=1)
    assert [r.sha256 for r in one_env] == [r.sha256 for r in results]


@pytest.mark.parametrize("kind", ["stage", "memory"])
def test_a_policy_that_knows_the_stage_completes_them(plan: list[takeover.Takeover],
                                                      kind: str) -> None:
    results = _run(belief(kind), plan)
    assert all(r.extra["takeover_completed"] and r.extra["broken"] is None for r in results)
    assert [r.score for r in results] == [SCORE_AFTER[t.stage_name] for t in plan]
    assert all(r.policy == f"belief_{kind}" for r in results)


def test_the_wrong_branch_fails_the_stage_it_took_over(plan: list[takeover.Takeover]) -> None:
    results = _run(belief("other_branch"), plan)
    for r, t in zip(results, plan, strict=True):
        assert not r.extra["takeover_completed"]
        assert r.extra["broken"] is not None  # the button too early, or pad B out of turn
        assert r.extra["takeover_outcome"] == "wrong_branch"
        assert r.stages == list(("tap_b", "tap_a_again", "press_button")[:t.stage])
        assert r.score == pytest.approx(0.25 * t.stage)  # the prefix's milestones only


class StillPolicy(Policy):
    """Holds every arm still: the right branch is never taken, nor the wrong one."""

    metadata = PolicyMetadata(name="still")

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        pass

    def act(self, obs: ObsBatch) -> np.ndarray:
        return np.zeros((self.num_envs, 16), np.float32)


def test_a_policy_that_never_moves_is_a_motor_failure(plan: list[takeover.Takeover]) -> None:
    results = _run(lambda envs, n: StillPolicy(n), plan[:2])
    assert [r.extra["takeover_outcome"] for r in results] == ["motor_failure"] * 2
    assert all(r.extra["broken"] is None for r in results)


def test_the_policy_observed_the_prefix_the_reset_option_plays(
        plan: list[takeover.Takeover]) -> None:
    """The history the policy saw is DESIGN 3.4's ``until_stage`` prefix, step for step."""
    takeover = plan[1]  # press_button: a prefix of 75 steps
    built: list[BeliefPolicy] = []

    def build(envs: Any, n: int) -> BeliefPolicy:
        built.append(BeliefPolicy(envs, "memory"))
        return built[-1]

    (result,) = _run(build, [takeover], num_envs=1)
    env = ltbench.make(TASK, obs_mode="privileged", **ENV)
    try:
        first, _ = env.reset(seed=takeover.seed, options={"prefix": "expert",
                                                          "until_stage": takeover.stage})
        prefix = env.unwrapped.prefix_trajectory["observations"]
    finally:
        env.close()
    seen = built[0].seen[0]
    assert len(prefix) == result.extra["takeover_step"] == takeover.step
    assert len(seen) > len(prefix)  # then it drove
    for mine, theirs in zip(seen, [*prefix, first], strict=False):
        for key, value in mine.items():
            np.testing.assert_array_equal(value, theirs[key])


def test_the_whole_episode_horizon_scores_the_rest(plan: list[takeover.Takeover]) -> None:
    good = _run(belief("memory"), plan[:2], horizon="episode")
    assert all(r.success and r.score == 1.0 and r.extra["takeover_completed"] for r in good)
    bad = _run(belief("other_branch"), plan[:2], horizon="episode")
    assert not any(r.success or r.extra["takeover_completed"] for r in bad)


def test_the_plan_recorded_in_worker_processes_is_the_same(plan: list[takeover.Takeover],
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          ) -> None:
    asked: list[int] = []
    real = decisions.collect_episodes

    def recording(*args: Any, **kwargs: Any) -> Any:
        asked.append(kwargs["workers"])
        return real(*args, **kwargs)

    monkeypatch.setattr(takeover, "collect_episodes", recording)
    assert takeover.prefix_plan(TASK, SEEDS, control_hz=HZ, workers=2) == plan
    assert asked == [2]  # the episodes were recorded in the worker pool


def test_rules_choose_the_takeovers(probe_set: decisions.ProbeSet) -> None:
    assert {t.stage_name for t in takeover.takeover_plan(probe_set, "first")} == {"tap_b"}
    assert {t.stage_name for t in takeover.takeover_plan(probe_set, "last")} == {"press_button"}
    named = takeover.takeover_plan(probe_set, "tap_a_again")
    assert [t.seed for t in named] == list(SEEDS)
    assert all(t.decision is None and t.step > 0 for t in named)
    with pytest.raises(UnknownNameError, match="Did you mean 'tap_b'"):
        takeover.takeover_plan(probe_set, "tap_c")
    with pytest.raises(ConfigError, match="horizon must be one of stage, episode"):
        _run("expert", named, horizon="stage_end")


def test_eval_cli_marks_prefix_episodes_in_the_csv(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from ltbench.core.policy import make_policy
    from ltbench.learning.learned import save_checkpoint

    env = ltbench.make(TASK, obs_mode="state", **ENV)
    untrained = make_policy("single_step", env, model={"d_model": 32, "n_blocks": 1})
    env.close()
    untrained.spec.control_hz = HZ
    ckpt = save_checkpoint(tmp_path / "ckpt", untrained.model, untrained.spec)
    csv = tmp_path / "results.csv"
    assert cli.main(["eval", "--checkpoint", str(ckpt), "--task", "Relay-v0", "--episodes", "1",
                     "--expert-prefix", "--csv", str(csv), "--json"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    rows = read_rows(csv)
    assert [(r["prefix"], r["takeover_stage"]) for r in rows] == [
        ("expert", "tap_b"), ("expert", "press_button")]
    assert [int(r["takeover_step"]) for r in rows] == [rec["takeover_step"] for rec in records]
    assert all(r["takeover_completed"] in ("0", "1") and r["eval_seed"] == "1000000"
               for r in rows)
    base = ["eval", "--checkpoint", str(ckpt), "--task", "Relay-v0", "--episodes", "1"]
    assert cli.main([*base, "--expert-prefix", "tap_c"]) == 2
    assert "Did you mean 'tap_b'" in capsys.readouterr().err
    assert cli.main([*base, "--prefix-horizon", "episode"]) == 2
    assert "--prefix-horizon needs --expert-prefix" in capsys.readouterr().err


def test_results_written_before_the_added_columns_still_read_and_migrate(
        tmp_path: Path) -> None:
    from ltbench.core.results import ADDED_COLUMNS
    from ltbench.core.types import EpisodeResult
    from ltbench.reporting.report import load_episodes

    old = [c for c in COLUMNS if c not in ADDED_COLUMNS]  # the first schema
    full = EpisodeResult(task=TASK, config=0, seed=1, score=0.5, success=False, stages=["tap_b"],
                         fired=[], recovered=[], steps=10, sha256="x", policy="random")
    row = episode_row(full)  # no rate or observation mode recorded: the setting is empty
    path = tmp_path / "old.csv"
    path.write_text(",".join(old) + "\n")
    append_rows(path, [row])  # fills none of the added columns: written in the file's own
    assert path.read_text().splitlines()[0] == ",".join(old)
    (back,) = read_rows(path)
    assert back["prefix"] == back["takeover_step"] == back["control_hz"] == ""
    episodes, _ = load_episodes([path])
    assert [e.key.setting for e in episodes] == ["setting unknown"]

    prefixed = {**row, "prefix": "expert", "takeover_stage": "tap_b", "takeover_step": 4,
                "takeover_completed": True, "takeover_outcome": "completed",
                "control_hz": 5, "obs_mode": "state"}
    assert append_rows(path, [prefixed]) == 1  # the file is rewritten with the whole header
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS) and len(lines) == 3
    first, second = read_rows(path)
    assert (first["score"], first["control_hz"], first["preset"], first["prefix"]) == (
        "0.5", "?", "?", "")  # the old row's setting is unknown, not empty
    assert (second["takeover_outcome"], second["control_hz"]) == ("completed", "5")
    assert not list(tmp_path.glob(".*migrating"))

    new = tmp_path / "new.csv"
    append_rows(new, [row, prefixed])  # the same seed twice: a prefix episode is its own key
    episodes, notes = load_episodes([path, new])
    # the old full episode (setting unknown) and the new one (no setting) stay apart; the
    # prefix episode is in both files and counts once
    assert sorted((e.key.mode, e.key.setting) for e in episodes) == [
        ("language", ""), ("language", "setting unknown"),
        ("language+prefix@tap_b", "5 Hz · state")]
    assert notes == ["1 duplicate rows (same episode key) counted once"]
