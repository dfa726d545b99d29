"""Run a policy on a task for a number of episodes and report each one.

Episode ``i`` of a run with seed ``S`` uses seed ``S + i`` for the
environment and the policy alike. Each episode's ``sha256`` hashes its whole
observation and action stream, so two runs can be compared bit for bit.

What every runner shares is here: the record of one episode as it runs
(:class:`Rollout`: steps, latencies, stream hash), each episode's reset
options (:func:`episode_options`), the :class:`EpisodeResult` of a finished
episode (:func:`episode_result`) and its JSON record and results row. This
module's :func:`run_episodes` plays one environment;
:mod:`ltbench.evaluation.vector` plays several side by side, and the
expert-prefix episodes (:func:`ltbench.evaluation.vector.run_prefix_episodes`,
on one environment or several), whose JSON records and results rows carry
:data:`ltbench.core.results.PREFIX_COLUMNS`.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, TypedDict, Unpack

import numpy as np

from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs, make_policy
from ltbench.core.results import PREFIX_COLUMNS
from ltbench.core.types import EpisodeResult


class StreamHash:
    """SHA-256 over observations (keys in sorted order) and actions."""

    def __init__(self) -> None:
        self._h = hashlib.sha256()

    def obs(self, obs: dict[str, Any]) -> None:
        for key in sorted(obs):
            self._h.update(key.encode())
            value = obs[key]
            if isinstance(value, str):
                self._h.update(value.encode())
            else:
                arr = np.ascontiguousarray(value)
                self._h.update(str(arr.dtype).encode())
                self._h.update(arr.tobytes())

    def action(self, action: np.ndarray) -> None:
        self._h.update(np.ascontiguousarray(action, dtype=np.float32).tobytes())

    def hexdigest(self) -> str:
        return self._h.hexdigest()


class Rollout:
    """One episode as it runs: its steps, per-step policy latencies, stream
    hash, last ``info`` and start time. :meth:`play` runs a closed-loop
    episode on one environment; the batched loop
    (:mod:`ltbench.evaluation.vector`) keeps one record per environment and
    fills it through :meth:`acted` and :meth:`stepped`. If the policy
    raises, the exception passes through and the record holds the episode as
    far as it got (the leaderboard records a sandboxed policy's failure that
    way)."""

    def __init__(self) -> None:
        self.steps = 0
        self.latencies: list[float] = []
        self.hash = StreamHash()
        self.info: dict[str, Any] = {}
        self.start = time.perf_counter()

    def play(self, env: Any, pol: Any, seed: int, options: dict[str, Any] | None) -> None:
        """Reset ``env`` and ``pol`` to ``seed`` and step until the episode ends."""
        obs, self.info = env.reset(seed=seed, options=options)
        self.hash.obs(obs)
        pol.reset(seeds=[seed])
        while True:
            t0 = time.perf_counter()
            action = pol.act(batch_obs(obs))[0]
            self.acted(action, time.perf_counter() - t0)
            obs, _, terminated, truncated, self.info = env.step(action)
            self.stepped(obs)
            if terminated or truncated:
                return

    def acted(self, action: np.ndarray, latency_s: float | None) -> None:
        """The action about to be stepped, and the seconds the policy took to
        choose it (``None``: the policy did not drive this step)."""
        if latency_s is not None:
            self.latencies.append(latency_s)
        self.hash.action(action)

    def stepped(self, obs: dict[str, Any]) -> None:
        """The observation a step returned."""
        self.hash.obs(obs)
        self.steps += 1

    def latency_ms(self) -> tuple[float, float]:
        """Mean and 95th percentile of the policy's step latency in ms (0
        when the policy drove no step)."""
        lat = np.asarray(self.latencies or [0.0]) * 1e3
        return float(lat.mean()), float(np.percentile(lat, 95))


def make_env(task: str, *, mode: str = "language", obs_mode: str = "state",
             render: bool = False, **env_kwargs: Any) -> Any:
    import ltbench

    return ltbench.make(task, mode=mode, obs_mode=obs_mode,
                        render_mode="rgb_array" if render else None, **env_kwargs)


class Playing(TypedDict, total=False):
    """The keywords every episode runner takes, besides its own.

    ``mode`` (default ``"language"``) and ``obs_mode`` (default ``"state"``)
    choose the task's variant and what the policy observes; ``perturb`` names
    one perturbation hook to schedule (none by default); ``env_kwargs`` and
    ``policy_kwargs`` go to the env's and the policy's constructors;
    ``options`` are the reset options every episode shares."""

    mode: str
    obs_mode: str
    perturb: str | None
    env_kwargs: dict[str, Any] | None
    policy_kwargs: dict[str, Any] | None
    options: dict[str, Any] | None


def mode_of(how: Playing) -> str:
    """The task mode of a runner's keywords (``"language"`` unless given)."""
    return how.get("mode", "language")


def obs_mode_of(how: Playing) -> str:
    """The observation mode of a runner's keywords (``"state"`` unless given)."""
    return how.get("obs_mode", "state")


def run_episodes(
    task: str,
    policy: str,
    *,
    seed: int,
    episodes: int = 1,
    video: str | Path | None = None,
    configs: Sequence[int] | None = None,
    split: str | None = None,
    **how: Unpack[Playing],
) -> Iterator[EpisodeResult]:
    """Yield one :class:`EpisodeResult` per episode, as each finishes.

    ``configs`` (one id per episode) or ``split`` (each reset draws from it)
    choose the configurations of a task with several; ``configs`` must have
    ``episodes`` entries. ``video`` (a folder or an ``.mp4`` file) records
    the episodes; the other keywords are :class:`Playing`'s.
    """
    per_episode = episode_options(episodes, reset_options(how), configs=configs, split=split)
    mode = mode_of(how)
    env = make_env(task, mode=mode, obs_mode=obs_mode_of(how), render=video is not None,
                   **(how.get("env_kwargs") or {}))
    folder, target = _video_paths(video)
    if folder is not None:
        from gymnasium.wrappers import RecordVideo

        env = RecordVideo(env, str(folder), episode_trigger=lambda _: True,
                          name_prefix=policy, disable_logger=True)
    try:
        pol = make_policy(policy, env, seed=seed, **(how.get("policy_kwargs") or {}))
        for i, episode in enumerate(per_episode):
            run = Rollout()
            run.play(env, pol, seed + i, episode)
            yield episode_result(env.unwrapped, run, seed + i, policy, mode)
    finally:
        env.close()
        if folder is not None and target is not None:
            _move_videos(folder, target)


def reset_options(how: Playing) -> dict[str, Any]:
    """The reset options every episode of a run shares: ``options``, with
    the perturbation ``perturb`` when given."""
    base = dict(how.get("options") or {})
    perturb = how.get("perturb")
    if perturb is not None:
        base["perturbations"] = [perturb]
    return base


def episode_options(episodes: int, base: dict[str, Any], *, configs: Sequence[int] | None,
                    split: str | None) -> list[dict[str, Any]]:
    """Each episode's reset options: ``base`` (:func:`reset_options`), and
    the episode's configuration (``configs``, one id per episode) or else the
    ``split`` its reset draws one from."""
    if configs is not None and len(configs) != episodes:
        raise ConfigError(f"configs has {len(configs)} entries for {episodes} episodes")
    if configs is not None:
        return [{**base, "config": int(c)} for c in configs]
    if split is not None:
        return [{**base, "split": split} for _ in range(episodes)]
    return [dict(base) for _ in range(episodes)]


def _video_paths(video: str | Path | None) -> tuple[Path | None, Path | None]:
    """Where ``RecordVideo`` writes, and the file the user named (if any).

    ``video`` is a folder (one ``<policy>-episode-<i>.mp4`` per episode) or a
    ``.mp4`` file: one episode is written to exactly that path, several to
    ``<stem>-<i>.mp4`` beside it."""
    if video is None:
        return None, None
    path = Path(video)
    if path.suffix.lower() != ".mp4":
        return path, None
    return path.parent / f".{path.stem}-recording", path


def _move_videos(folder: Path, target: Path) -> None:
    files = sorted(folder.glob("*.mp4"), key=lambda f: int(f.stem.rsplit("-", 1)[-1]))
    for i, f in enumerate(files):
        f.replace(target if len(files) == 1 else target.with_name(f"{target.stem}-{i}.mp4"))
    shutil.rmtree(folder, ignore_errors=True)


def episode_result(base: Any, run: Rollout, seed: int, policy: str, mode: str) -> EpisodeResult:
    """The :class:`EpisodeResult` of a finished episode: ``run``'s record
    (its last ``info`` the episode's end) on ``base``, the unwrapped env it
    ran on, which gives the task, configuration, split, control rate and
    observation mode."""
    info = run.info
    fired = list(info.get("fired", []))
    mean_ms, p95_ms = run.latency_ms()
    return EpisodeResult(
        task=base.task_id, config=int(getattr(base, "config", 0) or 0),
        seed=seed, score=float(info["score"]), success=bool(info["success"]),
        stages=list(info.get("stages", [])), fired=fired,
        recovered=[bool(f["recovered"]) for f in fired], steps=run.steps,
        sha256=run.hash.hexdigest(), mode=mode,
        split=str(getattr(base, "split", "test")), policy=policy,
        wall_s=time.perf_counter() - run.start, latency_ms_mean=mean_ms, latency_ms_p95=p95_ms,
        extra={"broken": info.get("broken")},
        control_hz=getattr(base, "control_hz", None),
        obs_mode=str(getattr(base, "obs_mode", "")),
    )


def episode_json(r: EpisodeResult) -> dict[str, Any]:
    """The JSON-lines record of DESIGN 5 (plus :data:`PREFIX_COLUMNS` for an
    expert-prefix episode)."""
    return {
        "task": r.task, "config": r.config, "seed": r.seed, "policy": r.policy, "mode": r.mode,
        "score": r.score, "success": r.success, "stages": r.stages, "fired": r.fired,
        "recovered": r.recovered, "steps": r.steps, "sha256": r.sha256,
        "broken": r.extra.get("broken"), "wall_s": round(r.wall_s, 4),
        **{k: r.extra[k] for k in PREFIX_COLUMNS if k in r.extra},
    }


def rate(control_hz: float | None) -> int | float | None:
    """A control rate as a results cell writes it (``5``, not ``5.0``)."""
    if control_hz is None:
        return None
    return int(control_hz) if float(control_hz).is_integer() else float(control_hz)


def episode_row(r: EpisodeResult, perturbation: str | None = None,
                context_length: int = 1, train_seed: int | None = None,
                preset: str | None = None, train_steps: int | None = None) -> dict[str, Any]:
    """The results-CSV row of an episode: ``preset`` and ``train_steps`` (the
    checkpoint's training, empty for a policy that is not trained) complete its
    setting (:data:`ltbench.core.results.SETTING_COLUMNS`) beside the rate and
    observation mode it ran at."""
    return {
        "task": r.task, "config": r.config, "split": r.split, "mode": r.mode,
        "perturbation": perturbation or "", "policy": r.policy,
        "context_length": context_length, "train_seed": "" if train_seed is None else train_seed,
        "eval_seed": r.seed, "control_hz": rate(r.control_hz), "obs_mode": r.obs_mode,
        "preset": preset, "train_steps": train_steps, "score": r.score, "success": r.success,
        "stages": r.stages,
        "steps": r.steps, "wall_s": round(r.wall_s, 4),
        "latency_ms_mean": round(r.latency_ms_mean, 4),
        "latency_ms_p95": round(r.latency_ms_p95, 4),
        "fired": [f["hook"] for f in r.fired], "recovered": r.recovered, "sha256": r.sha256,
        **{k: r.extra.get(k) for k in PREFIX_COLUMNS},  # empty for a full episode
    }
