"""The visuomotor path: a policy trained on camera images alone trains and evaluates."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import ltbench
from ltbench.cli.main import main
from ltbench.core.policy import make_policy
from ltbench.core.presets import preset
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.data.collect import CollectConfig, collect
from ltbench.learning.learned import LearnedPolicy, read_spec
from ltbench.learning.pipeline import model_overrides, train_policy

CAMERAS = ("bottom", "left_wrist", "right_wrist", "top")


def fresh_weights(policy: str) -> dict[str, torch.Tensor]:
    """The weights ``train_policy`` starts from: the policy built, untrained, the same way."""
    p = preset("tiny")
    env = ltbench.make("Relay-v0", obs_mode="rgb", control_hz=p.control_hz)
    try:
        learned = make_policy(policy, env, seed=0, model=model_overrides(p, policy))
    finally:
        env.close()
    assert isinstance(learned, LearnedPolicy)
    return {k: v.clone() for k, v in learned.model.state_dict().items()}


def test_single_step_trains_on_rgb_and_evaluates(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    report = collect(CollectConfig(task="Relay-v0", episodes=3, out=str(tmp_path / "data"),
                                   seed=0, noise=0.03, obs_mode="rgb", control_hz=5))
    ckpt = tmp_path / "ckpt"
    _, losses = train_policy("single_step", "Relay-v0", context_length=1, obs_mode="rgb",
                             data=report.path, out=str(ckpt), steps=4, progress=False)
    assert len(losses) == 4

    spec = read_spec(ckpt)
    assert spec.obs_mode == "rgb" and spec.control_hz == 5
    assert tuple(sorted(spec.model.cameras)) == CAMERAS
    assert spec.model.n_objects == 0  # images are all it sees of the scene

    before = fresh_weights("single_step")
    after = load_file(str(ckpt / "model.safetensors"))
    cnn = [k for k in after if k.startswith("encoder.cnns.")]
    assert {k.split(".")[2] for k in cnn} == set(CAMERAS)
    for key in cnn:  # every convolution and projection of every camera's CNN
        # Adam moves a weight with a gradient by ~lr (3e-3) a step; weight
        # decay alone would move it by ~1e-8
        assert (after[key] - before[key]).abs().max() > 1e-4, key

    rows = tmp_path / "eval.csv"
    code = main(["eval", "--checkpoint", str(ckpt), "--task", "Relay-v0", "--episodes", "1",
                 "--csv", str(rows)])
    assert code == 0, capsys.readouterr().err
    with rows.open() as f:
        (row,) = list(csv.DictReader(f))
    assert row["policy"] == "single_step" and row["task"] == "ltbench/Relay-v0"
    assert 0 < int(row["steps"]) <= 160  # 32 s at 5 Hz
    assert int(row["eval_seed"]) == EVAL_SEED_START  # disjoint from the collection's seeds
