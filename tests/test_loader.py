"""The sequence loader on small synthetic episodes: chunk targets, masks, pairing, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.learning.loader import Episode, SequenceBatch, SequenceLoader


def _episode(n: int, *, kind: str = "expert", config: int = 0, correction: str = "",
             tag: float = 0.0, instruction: str = "do it") -> Episode:
    """``actions[t] = t`` (every component) and ``obs["step"][t] = t``, so a
    batch says which episode steps it holds; ``obs["tag"]`` names the episode."""
    steps = np.arange(n)
    return Episode(
        obs={"step": steps.astype(np.float64), "tag": np.full(n, tag),
             "proprio": np.zeros((n, 2, 9)), "phase": np.full(n, int(kind == "video"))},
        instruction=instruction,
        actions=np.repeat(steps[:, None], 16, axis=1).astype(np.float32),
        stage=steps // 3,
        phase=np.full(n, int(kind == "video"), np.int64),
        is_correction=np.array([c == "C" for c in correction] if correction else [False] * n),
        kind=kind, config=config,
    )


def _loader(episodes: list[Episode], **kw: object) -> SequenceLoader:
    args: dict[str, object] = {"context_length": 16, "chunk_size": 4, "batch_size": 2}
    return SequenceLoader(episodes, **{**args, **kw})  # type: ignore[arg-type]


def test_chunk_targets_and_end_of_episode_padding() -> None:
    (batch,) = list(_loader([_episode(10)], batch_size=1).epoch())
    t = np.arange(10)
    assert batch.valid[0].tolist() == [True] * 10 + [False] * 6
    assert batch.loss_mask[0].tolist() == [True] * 10 + [False] * 6
    assert batch.episode_start[0].tolist() == [True] + [False] * 15
    assert np.array_equal(batch.stage[0, :10], t // 3)
    for h in range(4):
        inside = t + h < 10
        assert np.array_equal(batch.action_mask[0, :10, h], inside)  # past the end: masked
        assert np.array_equal(batch.actions[0, :10, h, 0], np.where(inside, t + h, 0))
    assert not batch.action_mask[0, 10:].any() and not batch.actions[0, 10:].any()
    assert batch.actions.shape == (1, 16, 4, 16) and batch.actions.dtype == np.float32
    assert batch.obs["proprio"].shape == (1, 16, 2, 9) and batch.obs["proprio"].dtype == np.float32
    assert batch.obs["instruction"] == ["do it"] == batch.instruction


def test_sequences_are_contiguous_and_chunks_reach_past_the_window_not_the_episode() -> None:
    loader = _loader([_episode(30), _episode(7, tag=1.0)], context_length=8, batch_size=64)
    batch = loader.sample()
    for b in range(64):
        n = int(batch.valid[b].sum())
        steps = batch.obs["step"][b, :n]
        length = 7 if batch.obs["tag"][b, 0] else 30
        assert n == min(8, length)
        assert np.array_equal(np.diff(steps), np.ones(n - 1))  # contiguous
        last = int(steps[-1])
        assert batch.action_mask[b, n - 1].tolist() == [last + h < length for h in range(4)]
        assert batch.actions[b, n - 1, 0, 0] == last
    assert {int(s) for s in batch.obs["step"][:, 0]} > {0}  # starts vary
    # each sequence says which episode step it starts at
    assert np.array_equal(batch.start_step, batch.obs["step"][:, 0].astype(np.int64))


def test_sampling_is_seeded_and_deterministic() -> None:
    episodes = [_episode(40), _episode(25, tag=1.0)]

    def draws(seed: int) -> list[SequenceBatch]:
        loader = _loader(episodes, context_length=8, seed=seed)
        return [loader.sample() for _ in range(3)]

    a, b, c = draws(1), draws(1), draws(2)
    assert all(np.array_equal(x.obs["step"], y.obs["step"]) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x.obs["step"], y.obs["step"]) for x, y in zip(a, c, strict=True))
    epoch = list(_loader(episodes, context_length=8, seed=1).epoch())
    covered = sorted((int(t), float(g)) for x in epoch for b in range(x.batch_size)
                     for t, g, v in zip(x.obs["step"][b], x.obs["tag"][b], x.valid[b],
                                        strict=True) if v)
    assert covered == sorted([(t, 0.0) for t in range(40)] + [(t, 1.0) for t in range(25)])


CORRECTIONS = "RRCCCRRCCR"


@pytest.mark.parametrize(
    ("mode", "loss"),
    [("full", [True] * 10), ("distillation", [c == "C" for c in CORRECTIONS])],
)
def test_dagger_masks_the_robots_own_steps_in_distillation(mode: str, loss: list[bool]) -> None:
    dagger = _episode(10, kind="dagger", correction=CORRECTIONS)
    (batch,) = list(_loader([dagger], batch_size=1, mode=mode).epoch())
    assert batch.valid[0, :10].all()  # the robot's steps stay in the context
    assert batch.loss_mask[0, :10].tolist() == loss
    if mode == "distillation":  # a correction chunk keeps only its correction entries
        assert batch.action_mask[0, 4].tolist() == [True, False, False, True]
        (expert,) = list(_loader([_episode(10)], batch_size=1, mode=mode).epoch())
        assert expert.loss_mask[0, :10].all()  # expert episodes keep their loss


def test_standard_dagger_keeps_only_correction_steps() -> None:
    dagger = _episode(10, kind="dagger", correction=CORRECTIONS)
    loader = _loader([dagger], batch_size=8, mode="dagger_standard")
    (batch,) = list(loader.epoch())
    rows = sorted(tuple(int(s) for s in batch.obs["step"][b][batch.valid[b]])
                  for b in range(batch.batch_size))
    assert rows == [(2, 3, 4), (7, 8)]
    assert batch.loss_mask.sum() == 5 and (batch.loss_mask == batch.valid).all()
    assert batch.episode_start[:, 0].all() and batch.episode_start[:, 1:].sum() == 0
    b = [int(batch.obs["step"][i, 0]) for i in range(2)].index(2)
    assert batch.action_mask[b, 0].tolist() == [True, True, True, False]  # run ends at 5
    with pytest.raises(ConfigError, match="no training steps"):
        _loader([_episode(5, kind="dagger", correction="RRRRR")], mode="dagger_standard")


def test_relabel_targets_the_experts_action_at_every_robot_step() -> None:
    dagger = _episode(10, kind="dagger", correction=CORRECTIONS)
    dagger.labels = -np.repeat(np.arange(10)[:, None], 16, axis=1).astype(np.float32)
    (batch,) = list(_loader([dagger, _episode(10, tag=1.0)], batch_size=2,
                            mode="relabel").epoch())
    b = int(np.flatnonzero(batch.obs["tag"][:, 0] == 0)[0])
    assert batch.loss_mask[b, :10].all()  # every step, the robot's own included
    t = np.arange(10)
    for h in range(4):  # targets are the expert's labels, not the executed actions
        assert np.array_equal(batch.actions[b, :10, h, 0], np.where(t + h < 10, -(t + h), 0))
    expert = 1 - b  # an expert episode keeps its own actions
    assert np.array_equal(batch.actions[expert, :10, 0, 0], t)
    unlabelled = _episode(10, kind="dagger", correction=CORRECTIONS)
    with pytest.raises(ConfigError, match="records no expert actions"):
        _loader([unlabelled], mode="relabel")


def test_paired_sequences_hold_the_video_first_then_the_robot_episode_of_its_config() -> None:
    videos = [_episode(5, kind="video", config=c, tag=10 + c, instruction="video")
              for c in (0, 1)]
    robots = [_episode(20, config=c, tag=c, instruction=f"robot {c}") for c in (0, 1)]
    orphan = _episode(20, config=7, tag=7)
    loader = _loader([*videos, *robots, orphan], context_length=12, batch_size=32,
                     pair_video=True)
    for batch in [loader.sample(), *loader.epoch()]:
        for b in range(batch.batch_size):
            tags = batch.obs["tag"][b]
            config = int(tags[5])
            assert config in (0, 1)  # the robot episode without a video never appears
            assert (tags[:5] == 10 + config).all()  # its configuration's video, first
            phase, valid = batch.obs["phase"][b], batch.valid[b]
            assert (phase[:5] == 1).all() and (phase[5:][valid[5:]] == 0).all()
            assert not batch.loss_mask[b, :5].any() and not batch.action_mask[b, :5].any()
            assert valid[:6].all() and (batch.loss_mask[b, 5:] == valid[5:]).all()
            assert batch.episode_start[b].tolist() == [True] + [False] * 11  # one context
            assert batch.instruction[b] == f"robot {config}"
    with pytest.raises(ConfigError, match="leaves no room"):
        _loader([*videos, *robots], context_length=5, pair_video=True)
    with pytest.raises(ConfigError, match="shared configuration"):
        _loader([videos[0], robots[1]], pair_video=True)


def test_a_video_alone_is_not_a_training_sequence_and_bad_arguments_raise() -> None:
    with pytest.raises(ConfigError, match="no training steps"):
        _loader([_episode(5, kind="video")])
    with pytest.raises(UnknownNameError, match="Did you mean 'distillation'"):
        _loader([_episode(5)], mode="distilation")
    with pytest.raises(ConfigError, match="chunk_size must be >= 1"):
        _loader([_episode(5)], chunk_size=0)
    with pytest.raises(ConfigError, match="observation keys"):
        other = _episode(5)
        other.obs.pop("tag")
        _loader([_episode(5), other])
