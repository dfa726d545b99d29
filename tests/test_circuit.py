"""Circuit-v0: the configuration table, split and instructions; the rubric,
order rule, power logic and perturbation driven by the expert; one-shot mode
(the demonstration carries the target, the robot phase does not)."""

from __future__ import annotations

import copy
import re
import warnings
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import ltbench  # noqa: F401  (registers the built-in tasks)
from ltbench.core.errors import ConfigError
from ltbench.core.wrappers import FlattenForSB3
from ltbench.envs.circuit import (
    BASE_HALF,
    HOME,
    KIND,
    PARTS,
    SLOT_X,
    SOCKET_TOP,
    CircuitEnv,
)
from ltbench.envs.circuit_configs import (
    CONTROLS,
    LOADS,
    N_CONFIGS,
    ONE_SHOT_INSTRUCTION,
    ORDERS,
    SLOTS,
    TEST_IDS,
    THREE_PIECE_PAIRS,
    TRAIN_IDS,
    TWO_PIECE_PARTNERS,
    CircuitConfig,
    all_configs,
    parse_instruction,
    split_ids,
)
from ltbench.envs.specs import CIRCUIT
from ltbench.evaluation.aliasing import LogisticProbe, Trajectory, audit, flatten_observation

HZ = 10
"""Most tests run at 10 Hz: every property below holds at any control rate."""
LIGHT_LOADS = ("red_led", "green_led", "colorful_led", "lamp")
ROW = {name: i for i, name in enumerate(CircuitEnv.object_names)}

if CIRCUIT.id not in gym.registry:
    gym.register(CIRCUIT.id, entry_point=CIRCUIT.entry_point,
                 max_episode_steps=CIRCUIT.max_episode_steps())


def _env(**kwargs: Any) -> CircuitEnv:
    kwargs.setdefault("control_hz", HZ)
    return CircuitEnv(**kwargs)


def _cfg(*, load: str = "red_led", middle: str | None = None, right: str = "wire",
         order: str = "left_first") -> CircuitConfig:
    for c in all_configs():
        if (c.load, c.middle, c.right, c.order) == (load, middle, right, order):
            return c
    raise AssertionError("no such configuration")


def _run_expert(env: CircuitEnv, limit_s: float = 90.0) -> list[dict[str, Any]]:
    """Step the expert to the episode's end; one record per step, with the
    state saved just before each step."""
    records = []
    for _ in range(round(limit_s * env.control_hz)):
        state = env.get_state()
        obs, reward, terminated, _, info = env.step(env.expert_action())
        records.append({"state": state, "obs": obs, "reward": reward, "info": info,
                        "terminated": terminated})
        if terminated:
            break
    return records


# ----------------------------------------------------------- the table
def test_the_table_has_exactly_the_80_configurations() -> None:
    configs = all_configs()
    assert len(configs) == N_CONFIGS == CIRCUIT.n_configs == 80
    assert [c.id for c in configs] == list(range(80))
    two = [c for c in configs if c.pieces == 2]
    three = [c for c in configs if c.pieces == 3]
    assert (len([c for c in two if c.control]), len([c for c in two if not c.control])) == (20, 10)
    assert (len([c for c in three if c.control]),
            len([c for c in three if not c.control])) == (40, 10)
    keys = {(c.load, c.middle, c.right, c.order) for c in configs}
    assert len(keys) == 80
    assert {c.load for c in configs} == set(LOADS)
    assert {c.right for c in two} == set(TWO_PIECE_PARTNERS) and all(c.middle is None for c in two)
    assert {(c.middle, c.right) for c in three} == set(THREE_PIECE_PAIRS)
    for c in configs:
        assert c.sequence == (tuple(c.slots) if c.order == "left_first" else tuple(c.slots)[::-1])
        assert c.milestones[: c.pieces] == ("place_first", "place_second", "place_third")[
            : c.pieces]
        assert (c.milestones[-1] == "turn_on") == (c.control in CONTROLS)


def test_ids_are_stable() -> None:
    """The documented id formula, and a few ids written out: changing the
    table's order would silently relabel every results CSV."""
    for c in all_configs():
        li = LOADS.index(c.load)
        oi = ORDERS.index(c.order)
        if c.middle is None:
            assert c.id == 2 * (3 * li + TWO_PIECE_PARTNERS.index(c.right)) + oi
        else:
            assert c.id == 30 + 2 * (5 * li + THREE_PIECE_PAIRS.index((c.middle, c.right))) + oi
    assert all_configs()[0].instruction == (
        "assemble red LED in left, snap wire in right, left first")
    assert all_configs()[5].instruction == (
        "assemble red LED in left, press button in right, right first")
    assert all_configs()[79].instruction == (
        "assemble motor in left, press button in middle, snap wire in right, right first")


def test_the_split_is_fixed_disjoint_and_compositional() -> None:
    train, test = split_ids("train"), split_ids("test")
    assert train == TRAIN_IDS and test == TEST_IDS
    assert len(train) == 20 and len(test) == 60 and not set(train) & set(test)
    assert set(train) | set(test) == set(range(80))
    assert CIRCUIT.split_sizes == {"train": 20, "test": 60}
    rule = []
    for i in range(5):
        rule += [2 * (3 * i + i % 3) + i % 2, 2 * (3 * i + (i + 1) % 3) + (i + 1) % 2,
                 30 + 2 * (5 * i + i) + i % 2, 30 + 2 * (5 * i + (i + 2) % 5) + (i + 1) % 2]
    assert tuple(rule) == train
    configs = all_configs()
    for half in (train, test):
        assert {configs[i].pieces for i in half} == {2, 3}
        assert {bool(configs[i].control) for i in half} == {True, False}
    seen = [configs[i] for i in train]
    assert {c.load for c in seen} == set(LOADS)
    assert {c.right for c in seen if c.pieces == 2} == set(TWO_PIECE_PARTNERS)
    assert {(c.middle, c.right) for c in seen if c.pieces == 3} == set(THREE_PIECE_PAIRS)
    assert {c.order for c in seen} == set(ORDERS)
    with pytest.raises(ValueError, match=r"'val'.*Valid: test, train"):
        split_ids("val")


def test_instructions_round_trip_for_all_80() -> None:
    texts = set()
    for c in all_configs():
        assert parse_instruction(c.instruction) == c
        assert len(c.instruction) <= CircuitEnv.instruction_max_length
        texts.add(c.instruction)
    assert len(texts) == 80


@pytest.mark.parametrize("text", [
    "build red LED in left, snap wire in right, left first",
    "assemble red LED in left, snap wire in right, sideways",
    "assemble blue LED in left, snap wire in right, left first",
    "assemble snap wire in left, red LED in right, left first",
    "assemble red LED in left, red LED in left, left first",
])
def test_malformed_instructions_are_refused(text: str) -> None:
    with pytest.raises(ConfigError):
        parse_instruction(text)


# ------------------------------------------------ choosing configurations
def test_config_and_split_choose_the_target() -> None:
    env = _env()
    obs, info = env.reset(seed=0, options={"config": 44})
    assert env.config == 44 == info["config"] and env.split == "test"
    assert obs["instruction"] == all_configs()[44].instruction
    assert env.observation_space.contains(obs)
    drawn = set()
    for seed in range(12):
        env.reset(seed=seed, options={"split": "train"})
        drawn.add(env.config)
    assert drawn <= set(TRAIN_IDS) and len(drawn) > 3
    env.reset(seed=5, options={"split": "test"})
    first = env.config
    env.reset(seed=5, options={"split": "test"})
    assert env.config == first in TEST_IDS  # drawn with the env's rng
    with pytest.raises(ConfigError, match=r"\[0, 79\].*80"):
        env.reset(seed=0, options={"config": 80})
    with pytest.raises(ValueError, match=r"'dev'.*Valid: test, train"):
        env.reset(seed=0, options={"split": "dev"})
    with pytest.raises(ConfigError, match="config"):
        CircuitEnv(config=-1)
    fixed = CircuitEnv(config=7, control_hz=HZ)
    fixed.reset(seed=3)
    assert fixed.config == 7


def test_layout_depends_on_the_seed_only() -> None:
    env = _env()
    a, _ = env.reset(seed=3, options={"config": 0})
    b, _ = env.reset(seed=3, options={"config": 77})
    c, _ = env.reset(seed=4, options={"config": 0})
    np.testing.assert_array_equal(a["objects"], b["objects"])
    np.testing.assert_array_equal(a["proprio"], b["proprio"])
    assert np.abs(a["objects"] - c["objects"]).max() > 0.01


# ------------------------------------------------------- rubric classes
RUBRIC_CLASSES = {
    "2-piece": (_cfg(right="wire"), 2, 1 / 2),
    "2-piece+control": (_cfg(load="lamp", right="switch", order="right_first"), 3, 1 / 3),
    "3-piece": (_cfg(load="motor", middle="wire", right="wire", order="right_first"), 3, 1 / 3),
    "3-piece+control": (_cfg(load="green_led", middle="button", right="wire"), 4, 1 / 4),
}


@pytest.fixture(scope="module")
def expert_runs() -> dict[str, tuple[CircuitEnv, list[dict[str, Any]]]]:
    runs = {}
    for name, (cfg, _, _) in RUBRIC_CLASSES.items():
        env = _env(obs_mode="privileged")
        env.reset(seed=11, options={"config": cfg.id})
        runs[name] = (env, _run_expert(env))
    return runs


@pytest.mark.parametrize("name", list(RUBRIC_CLASSES))
def test_rubric_per_class(expert_runs: dict[str, Any], name: str) -> None:
    cfg, k, share = RUBRIC_CLASSES[name]
    env, records = expert_runs[name]
    last = records[-1]["info"]
    assert last["success"] and last["score"] == pytest.approx(1.0) and last["broken"] is None
    rewards = [r["reward"] for r in records if r["reward"] != 0]
    assert len(rewards) == k and rewards == pytest.approx([share] * k)
    assert sum(r["reward"] for r in records) == pytest.approx(1.0)
    for r in records:
        parts = {key: v for key, v in r["info"].items() if key.startswith("rubric/")}
        assert sum(parts.values()) == pytest.approx(r["info"]["score"], abs=1e-12)
    rewarded = [r["info"]["stage_name"] for r in records if r["reward"] > 0]
    assert rewarded == [*cfg.milestones[1:], "done"]
    assert last["stages"] == [*cfg.milestones[1:], "done"]
    assert records[0]["obs"]["stage"] == env.stage_names.index("place_first")


@pytest.mark.parametrize("name", list(RUBRIC_CLASSES))
def test_stopping_early_keeps_the_partial_score(expert_runs: dict[str, Any], name: str) -> None:
    """From the saved state after each milestone, an idle robot keeps that score."""
    cfg, k, share = RUBRIC_CLASSES[name]
    env, records = expert_runs[name]
    changes = [i for i, r in enumerate(records) if r["reward"] > 0][:-1]
    assert len(changes) == k - 1
    for n, i in enumerate(changes, start=1):
        env.set_state(records[i + 1]["state"])
        for _ in range(3 * HZ):
            _, _, terminated, _, info = env.step(np.zeros(16, np.float32))
        assert not terminated and not info["success"]
        assert info["score"] == pytest.approx(n * share)
        assert info["stage_name"] == cfg.milestones[n]


def _replay(env: CircuitEnv, seed: int, config: int, actions: list[np.ndarray]) -> dict[str, Any]:
    env.reset(seed=seed, options={"config": config})
    info: dict[str, Any] = {}
    for a in actions:
        _, _, terminated, _, info = env.step(a)
        if terminated:
            break
    return info


def _expert_actions_until_install(seed: int, config: int, installs: int) -> list[np.ndarray]:
    driver = _env()
    driver.reset(seed=seed, options={"config": config})
    actions = []
    while len(driver.task_state.installs) < installs:
        actions.append(driver.expert_action())
        driver.step(actions[-1])
    return actions


def test_wrong_order_scores_zero_and_ends_the_episode() -> None:
    """The expert of the right-first twin, replayed on the left-first target
    (same seed, so the same layout), installs R first."""
    left = _cfg(load="red_led", middle="wire", right="switch")
    right = _cfg(load="red_led", middle="wire", right="switch", order="right_first")
    actions = _expert_actions_until_install(2, right.id, 1)
    info = _replay(_env(), 2, left.id, actions)
    assert info["broken"] is not None and "order" in info["broken"]
    assert info["score"] == 0.0 and not info["success"]
    assert all(v == 0.0 for key, v in info.items() if key.startswith("rubric/"))
    # after a correct first piece, the wrong order still zeroes the score:
    # the twin's expert takes over from the saved state with L in, and goes
    # for R while the left-first target wants M next
    env = _env()
    first = _expert_actions_until_install(6, left.id, 1)
    assert _replay(env, 6, left.id, first)["score"] == pytest.approx(0.25)
    twin_env = _env()
    twin_env.reset(seed=6, options={"config": right.id})
    twin_env.set_state(_with_config(env.get_state(), right.id))
    info = {}
    for _ in range(30 * HZ):
        action = twin_env.expert_action()
        twin_env.step(action)
        _, _, terminated, _, info = env.step(action)
        if terminated:
            break
    assert info["score"] == 0.0 and info["broken"] == "wrong order: R installed before M"


def _with_config(snapshot: dict[str, Any], config: int) -> dict[str, Any]:
    out = copy.deepcopy(snapshot)
    out["task"].config = config
    return out


def test_wrong_component_scores_zero() -> None:
    green = _cfg(load="green_led", right="wire")
    red = _cfg(load="red_led", right="wire")
    actions = _expert_actions_until_install(4, green.id, 1)
    info = _replay(_env(), 4, red.id, actions)
    assert info["score"] == 0.0 and "wrong component" in info["broken"]


def test_a_slot_the_target_leaves_empty_scores_zero() -> None:
    """The paper zeroes a wrong order only; ltbench also a part put in a slot
    the target leaves empty (the envs' docstring says why). The expert of
    the three-piece twin, replayed on the two-piece target (same seed, same
    layout): L is right, then M, which the target leaves empty."""
    two = _cfg(load="red_led", right="wire")
    three = _cfg(load="red_led", middle="wire", right="wire")
    actions = _expert_actions_until_install(4, three.id, 2)
    info = _replay(_env(), 4, two.id, actions)
    assert info["score"] == 0.0 and not info["success"]
    assert info["broken"] is not None and info["broken"].startswith("wrong slot")


# --------------------------------------------------------- power on
def _success_state(config: CircuitConfig, seed: int = 1) -> tuple[CircuitEnv, dict[str, Any]]:
    env = _env(render_mode="rgb_array")
    env.reset(seed=seed, options={"config": config.id})
    records = _run_expert(env)
    assert records[-1]["info"]["success"]
    return env, records[-1]["obs"]


def test_a_powered_led_lights_in_images_and_state() -> None:
    env, obs = _success_state(_cfg(load="colorful_led", right="switch"))
    assert env.powered() and env.lit_load() == "colorful_led" and env.switch_on()
    glow = obs["objects"][ROW["glow"]]
    assert glow[7] == 1.0
    assert glow[2] > obs["objects"][ROW["colorful_led"]][2] + BASE_HALF[2]
    assert abs(glow[0] - SLOT_X["L"]) < 0.002  # the light is in slot L
    switch_cap_z = obs["objects"][ROW["switch_cap"]][2]
    lit = env.render_camera("top", 96, 96)
    env.task_state.switch_on = False  # switch it off (a state, not an action)
    obs, *_ = env.step(np.zeros(16, np.float32))
    assert not env.powered() and obs["objects"][ROW["glow"]][7] == 0.0
    assert obs["objects"][ROW["switch_cap"]][2] > switch_cap_z + 0.001  # the cap came up
    dark = env.render_camera("top", 96, 96)
    assert np.abs(lit.astype(int) - dark.astype(int)).max() > 60


def test_a_powered_motor_turns() -> None:
    env, obs = _success_state(_cfg(load="motor", right="wire"))
    assert env.powered() and obs["objects"][ROW["glow"]][7] == 0.0  # a motor does not glow
    q0 = obs["objects"][ROW["motor_rotor"]][3:7].copy()
    a0 = env.rotor_angle()
    for _ in range(HZ):
        obs, *_ = env.step(np.zeros(16, np.float32))
    assert env.rotor_angle() - a0 > 1.0  # about 2 pi rad/s
    assert np.abs(obs["objects"][ROW["motor_rotor"]][3:7] - q0).max() > 0.1


def test_a_press_button_conducts_only_while_held() -> None:
    env, _ = _success_state(_cfg(load="lamp", right="button"))
    assert env.powered() and env.button_pressed()
    action = np.zeros(16, np.float32)
    action[10] = 1.0  # the right arm rises off the button
    for _ in range(HZ):
        env.step(action)
    assert not env.button_pressed() and not env.powered()


# ------------------------------------------------------ perturbation
def test_remove_component_is_recovered_by_the_expert() -> None:
    env = _env()
    cfg = _cfg(load="red_led", middle="wire", right="button", order="right_first")
    env.reset(seed=8, options={"config": cfg.id, "perturbations": ["remove_component"]})
    records = _run_expert(env)
    info = records[-1]["info"]
    assert info["success"]
    (fired,) = info["fired"]
    assert fired["hook"] == "remove_component" and fired["undid_stage"] and fired["recovered"]
    scores = [r["info"]["score"] for r in records]
    drop = next(i for i in range(1, len(scores)) if scores[i] < scores[i - 1])
    assert scores[drop - 1] == pytest.approx(0.25) and scores[drop] == 0.0
    assert drop == fired["step"] - 1
    assert min(r["reward"] for r in records) == pytest.approx(-0.25)


# ------------------------------------------------------ one-shot mode
DEMO_PAIRS = (0, 3, 9, 10, 16, 19, 30, 35, 43, 46, 54, 61, 67, 78)
"""Configurations whose demonstrations the tests decode, each with its
order twin (``id ^ 1``): every load, partner, pair and order. The figure
for all 80 is in the task's notes (``decode_demonstration`` over every id)."""


def record_demonstration(env: CircuitEnv, config: int, seed: int) -> dict[str, Any]:
    """A demonstration's phase-1 observations and the first robot-phase one."""
    obs, _ = env.reset(seed=seed, options={"config": config})
    demo = [obs]
    while obs["phase"] == 1:
        obs, *_ = env.step(env.expert_action())
        demo.append(obs)
    return {"demo": demo[:-1], "first": demo[-1], "seed": seed}


@pytest.fixture(scope="module")
def demonstrations() -> dict[int, dict[str, Any]]:
    """The demonstrations of ``DEMO_PAIRS`` and their twins; a twin pair
    shares its layout seed."""
    env = _env(mode="one_shot", obs_mode="privileged", control_hz=5)
    return {c: record_demonstration(env, c, seed=k)
            for k, base in enumerate(DEMO_PAIRS) for c in (base, base ^ 1)}


def decode_demonstration(observations: list[dict[str, Any]]) -> CircuitConfig:
    """Read the target from demonstration-phase observations alone: the
    parts that come to rest in a slot, in the order they arrive."""
    seated_z = SOCKET_TOP + BASE_HALF[2]
    order: list[str] = []
    slots: dict[str, str] = {}
    for obs in observations:
        assert obs["phase"] == 1 and obs["instruction"] == ONE_SHOT_INSTRUCTION
        for part in PARTS:
            row = obs["objects"][ROW[part]]
            if row[7] != 1.0 or abs(row[2] - seated_z) > 0.002 or abs(row[1] - 0.2) > 0.002:
                continue
            for slot in SLOTS:
                if abs(row[0] - SLOT_X[slot]) < 0.002 and slot not in slots:
                    slots[slot] = KIND[part]
                    order.append(slot)
    first = order[0]
    return next(c for c in all_configs() if c.slots == slots
                and c.order == ("left_first" if first == "L" else "right_first"))


def test_the_demonstration_carries_the_target(demonstrations: dict[int, Any]) -> None:
    for c, record in demonstrations.items():
        assert decode_demonstration(record["demo"]).id == c
        hand = [o["objects"][ROW["hand"]][7] for o in record["demo"]]
        assert np.mean(hand) > 0.5  # the hand is in view through the demonstration
        assert record["first"]["objects"][ROW["hand"]][7] == 0.0


def test_the_robot_phase_does_not_show_the_target(demonstrations: dict[int, Any]) -> None:
    """The first robot-phase observation is the same for every configuration
    of a layout seed, so a probe on it sits at chance."""
    by_seed: dict[int, list[dict[str, Any]]] = {}
    for record in demonstrations.values():
        by_seed.setdefault(record["seed"], []).append(record["first"])
    for firsts in by_seed.values():
        for obs in firsts[1:]:
            assert obs["phase"] == 0 and obs["instruction"] == ONE_SHOT_INSTRUCTION
            np.testing.assert_array_equal(obs["objects"], firsts[0]["objects"])
            np.testing.assert_array_equal(obs["proprio"], firsts[0]["proprio"])
    assert np.abs(by_seed[0][0]["objects"] - by_seed[1][0]["objects"]).max() > 0.01
    assert all(len(firsts) == 2 for firsts in by_seed.values())
    # a configuration probe (left-first or right-first) on that observation:
    # fitted on half the twin pairs, tested on the others
    ids = list(demonstrations)
    y = np.array([all_configs()[c].order == "right_first" for c in ids])
    fit = np.array([k < len(ids) // 2 for k in range(len(ids))])
    for with_hidden, expected in ((False, 0.5), (True, 1.0)):
        x = np.stack([flatten_observation(demonstrations[c]["first"], with_hidden=with_hidden)
                      for c in ids])
        predicted = LogisticProbe.fit(x[fit], y[fit]).predict(x[~fit])
        assert np.mean(predicted == y[~fit]) == expected


def test_actions_during_the_demonstration_change_nothing() -> None:
    rng = np.random.default_rng(0)
    streams = []
    for policy in ("zeros", "random"):
        env = _env(mode="one_shot", control_hz=5)
        obs, _ = env.reset(seed=9, options={"config": 61})
        stream = [obs]
        while obs["phase"] == 1:
            a = (np.zeros(16, np.float32) if policy == "zeros"
                 else rng.uniform(-1, 1, 16).astype(np.float32))
            obs, reward, terminated, _, info = env.step(a)
            assert reward == 0.0 and info["score"] == 0.0 and not terminated
            stream.append(obs)
        streams.append(stream)
    assert len(streams[0]) == len(streams[1])
    for a, b in zip(*streams, strict=True):
        np.testing.assert_array_equal(a["objects"], b["objects"])
        np.testing.assert_array_equal(a["proprio"], b["proprio"])
        assert a["phase"] == b["phase"]
    parked = streams[0][-1]["proprio"][:, :3]
    np.testing.assert_allclose(parked, [HOME["left"], HOME["right"]], atol=0.002)


def _trajectory(env: CircuitEnv, seed: int, config: int) -> Trajectory:
    obs, info = env.reset(seed=seed, options={"config": config})
    rows: dict[str, list[Any]] = {"f": [], "h": [], "s": [], "a": [], "i": []}
    while True:
        action = env.expert_action().astype(np.float64)
        rows["f"].append(flatten_observation(obs, with_hidden=False))
        rows["h"].append(obs["hidden"])
        rows["s"].append(info["stage"])
        rows["a"].append(action)
        rows["i"].append(obs["instruction"])
        obs, _, terminated, _, info = env.step(action)
        if terminated:
            assert info["success"]
            break
    return Trajectory(task=CIRCUIT.id, seed=seed, features=np.stack(rows["f"]),
                      hidden=np.stack(rows["h"]), stage=np.array(rows["s"]),
                      actions=np.stack(rows["a"]), stage_names=env.stage_names,
                      instructions=tuple(rows["i"]), chunk_steps=max(2, round(0.5 * HZ)))


def test_one_shot_audit_pairs_layouts_across_configurations() -> None:
    """Two seeds, each with two configurations: aliased points at the start
    of the robot phase; none once the target (``hidden``) is added."""
    env = _env(mode="one_shot", obs_mode="privileged")
    trajectories = [_trajectory(env, seed, config) for seed in (0, 1) for config in (12, 45)]
    plain = audit(trajectories, with_hidden=False)
    assert plain["aliased_decision_points"] > 0
    assert all(p["stages"] == ["place_first", "place_first"] for p in plain["points"])
    assert all(p["seeds"][0] == p["seeds"][1] for p in plain["points"])
    assert audit(trajectories, with_hidden=True)["aliased_decision_points"] == 0


def test_one_shot_expert_and_episode() -> None:
    env = _env(mode="one_shot")
    obs, info = env.reset(seed=3, options={"config": 47})
    assert obs["phase"] == 1 and info["stage_name"] == "demonstration"
    records = _run_expert(env)
    phases = [r["obs"]["phase"] for r in records]
    switch = phases.index(0)
    assert all(p == 1 for p in phases[:switch]) and all(p == 0 for p in phases[switch:])
    assert 8 < switch / HZ < 25
    assert records[-1]["info"]["success"]
    assert (len(records) / HZ) < CIRCUIT.episode_seconds
    assert records[-1]["info"]["stages"][0] == "place_first"


def test_expert_prefix_runs_the_demonstration() -> None:
    env = _env(mode="one_shot")
    obs, info = env.reset(seed=2, options={"config": 20, "prefix": "expert",
                                           "until_stage": "place_first"})
    assert obs["phase"] == 0 and info["stage_name"] == "place_first" and info["score"] == 0


# ------------------------------------------------------ contract bits
@pytest.mark.parametrize("mode", ["language", "one_shot"])
def test_check_env_both_modes(mode: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        env = _env(mode=mode, obs_mode="privileged")
        env.action_space.seed(0)
        check_env(env, skip_render_check=True)
        flat = FlattenForSB3(gym.make(CIRCUIT.id, mode=mode, control_hz=HZ))
        flat.action_space.seed(0)
        sb3_check_env(flat, warn=True)


@pytest.fixture
def mid_episode() -> Iterator[CircuitEnv]:
    env = _env(mode="one_shot")
    env.reset(seed=4, options={"config": 66})
    yield env
    env.close()


def test_saved_state_restores_the_episode(mid_episode: CircuitEnv) -> None:
    env = mid_episode
    for _ in range(40):
        env.step(env.expert_action())
    snapshot = env.get_state()
    first = [env.step(env.expert_action())[0] for _ in range(30)]
    env.set_state(snapshot)
    again = [env.step(env.expert_action())[0] for _ in range(30)]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a["objects"], b["objects"])
        assert a["phase"] == b["phase"]


def test_same_seed_same_episode_one_shot() -> None:
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (150, 16)).astype(np.float32)
    streams = []
    for _ in range(2):
        env = _env(mode="one_shot")
        obs, _ = env.reset(seed=5)
        stream = [obs]
        for a in actions:
            stream.append(env.step(a)[0])
        streams.append(stream)
    for a, b in zip(*streams, strict=True):
        np.testing.assert_array_equal(a["objects"], b["objects"])
        np.testing.assert_array_equal(a["proprio"], b["proprio"])


def test_unknown_hook_lists_the_valid_one() -> None:
    with pytest.raises(ValueError, match=re.escape("Valid: remove_component")):
        _env(perturbations=["remove_roof"])
