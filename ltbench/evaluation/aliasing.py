"""The aliasing audit and the stage probe (DESIGN 3.2).

Both replay noise-free expert episodes in ``obs_mode="privileged"`` and look at
what a policy would see.

- The **audit** finds *aliased decision points*: pairs of timesteps, in one
  episode or in two, whose observations match within the tolerances below
  while the expert's next action chunks differ by more than a threshold. A
  memoryless policy cannot act right at both timesteps of such a pair. With
  ``with_hidden=True`` the task's ``hidden`` vector is compared too (never
  ``stage``), and a task whose hidden state explains its aliasing then has
  none.
- The **stage probe** trains a classifier on single observations to tell two
  aliased stages apart and tests it where their observations match: it must
  stay near chance on the plain observation, reach 95% with ``hidden``
  added, and find a planted 2 mm leak, which shows it has the power to find a
  real one.

Matching rule (:func:`match_features`), applied to the features that
:func:`flatten_observation` lays out:

- positions: each 3D point (palm, object) within ``POSITION_TOLERANCE_M``
  (5 mm, Euclidean distance), and each finger opening within the same 5 mm;
- orientations: each quaternion within ``ANGLE_TOLERANCE_DEG`` (3 degrees of
  rotation; ``q`` and ``-q`` are the same rotation). Two all-zero quaternions
  (an object no camera sees) match;
- flags (holding, visible, phase) identical, and the instruction identical;
- with ``hidden``: every entry within ``HIDDEN_TOLERANCE`` (1e-6).

Action difference (:func:`chunk_difference`): the mean over a chunk's steps
of the L2 norm of the difference of the translation parts (action indices
0:3 and 8:11, both arms). The threshold, 0.25, sits between timing jitter and
a real change of plan: Relay's expert moves at 0.08 m/s, about 0.53 in
action units (an action of 1 moves 0.15 m/s), so a reversal of direction
differs by about 1.07 per step, while two neighbouring timesteps of one
motion differ in the few steps where the motion turns: at most 0.10 over 20
Relay episodes at 30 Hz (0.13 at 10 Hz), with 0.5 s chunks.

Candidate pairs come from a k-d tree over the positions, flags and scaled
``hidden`` (Chebyshev radius 5 mm), so the audit costs about as much as the
pairs it finds: 20 Relay episodes (12k timesteps) take under a second.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from ltbench.core.errors import ConfigError
from ltbench.core.types import ACTION_DIM, ARM_NAMES

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

POSITION_TOLERANCE_M = 0.005
"""Largest distance between two matching positions (and finger openings)."""
ANGLE_TOLERANCE_DEG = 3.0
"""Largest rotation between two matching orientations."""
HIDDEN_TOLERANCE = 1e-6
"""Largest difference between two matching ``hidden`` entries."""
ACTION_THRESHOLD = 0.25
"""Default chunk difference above which two expert chunks count as different."""
TRANSLATION_INDICES = np.r_[0:3, 8:11]
"""The translation parts of the 16-dimensional action (left arm, right arm)."""
MAX_LISTED_POINTS = 200
"""How many aliased points an audit lists (all are counted)."""

PROPRIO_FIELDS = 9
"""Per arm: x, y, z, qw, qx, qy, qz, opening (m), holding flag."""
OBJECT_FIELDS = 8
"""Per object: x, y, z, qw, qx, qy, qz, visible flag."""


# --------------------------------------------------------------------- layout
@dataclass(frozen=True)
class FeatureLayout:
    """Which columns of a flattened observation hold what.

    The flat vector is ``proprio`` (arms x 9, row-major), then ``objects``
    (n x 8, row-major), then ``phase``, then (with hidden) ``hidden``.
    """

    n_arms: int
    n_objects: int
    n_hidden: int
    """0 when the features carry no ``hidden``."""

    @property
    def size(self) -> int:
        return self.n_arms * PROPRIO_FIELDS + self.n_objects * OBJECT_FIELDS + 1 + self.n_hidden

    def _row_starts(self) -> tuple[list[int], list[int]]:
        arms = [PROPRIO_FIELDS * k for k in range(self.n_arms)]
        base = self.n_arms * PROPRIO_FIELDS
        objects = [base + OBJECT_FIELDS * i for i in range(self.n_objects)]
        return arms, objects

    @property
    def points(self) -> IntArray:
        """(k, 3) columns of each 3D position (palms, then objects)."""
        arms, objects = self._row_starts()
        return np.array([[s, s + 1, s + 2] for s in arms + objects], dtype=np.int64)

    @property
    def openings(self) -> IntArray:
        """(n_arms,) columns of the finger openings (metres)."""
        arms, _ = self._row_starts()
        return np.array([s + 7 for s in arms], dtype=np.int64)

    @property
    def quaternions(self) -> IntArray:
        """(k, 4) columns of each quaternion (w, x, y, z)."""
        arms, objects = self._row_starts()
        return np.array([[s + 3, s + 4, s + 5, s + 6] for s in arms + objects], dtype=np.int64)

    @property
    def flags(self) -> IntArray:
        """Columns that must be identical: holding, visible, phase."""
        arms, objects = self._row_starts()
        phase = self.n_arms * PROPRIO_FIELDS + self.n_objects * OBJECT_FIELDS
        return np.array([s + 8 for s in arms] + [s + 7 for s in objects] + [phase],
                        dtype=np.int64)

    @property
    def hidden(self) -> IntArray:
        start = self.size - self.n_hidden
        return np.arange(start, self.size, dtype=np.int64)

    def object_column(self, index: int, coordinate: int) -> int:
        """The column of coordinate ``coordinate`` (0..7) of object ``index``."""
        if not (0 <= index < self.n_objects and 0 <= coordinate < OBJECT_FIELDS):
            raise ConfigError(
                f"object {index}, coordinate {coordinate} is outside the layout "
                f"({self.n_objects} objects of {OBJECT_FIELDS} fields)"
            )
        return self.n_arms * PROPRIO_FIELDS + OBJECT_FIELDS * index + coordinate


def flatten_observation(obs: dict[str, Any], with_hidden: bool) -> FloatArray:
    """One state observation as a flat float vector (see :class:`FeatureLayout`).

    ``instruction`` (a string) is left out and compared on its own;
    ``stage`` never enters. ``with_hidden`` needs a privileged observation.
    """
    proprio = np.asarray(obs["proprio"], dtype=np.float64)
    if proprio.ndim != 2 or proprio.shape[1] != PROPRIO_FIELDS:
        raise ConfigError(f"proprio must have shape (arms, {PROPRIO_FIELDS}), got {proprio.shape}")
    if "objects" not in obs:
        raise ConfigError("the observation has no 'objects'; use obs_mode 'state' or 'privileged'")
    objects = np.asarray(obs["objects"], dtype=np.float64).reshape(-1, OBJECT_FIELDS)
    parts = [proprio.ravel(), objects.ravel(), np.array([float(obs["phase"])])]
    if with_hidden:
        if "hidden" not in obs:
            raise ConfigError("with_hidden needs obs_mode='privileged' (no 'hidden' key)")
        parts.append(np.asarray(obs["hidden"], dtype=np.float64).ravel())
    return np.concatenate(parts)


# ----------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class Trajectory:
    """One noise-free expert episode, one row per decision (before its action)."""

    task: str
    seed: int
    features: FloatArray
    """(T, F) :func:`flatten_observation` without hidden."""
    hidden: FloatArray
    """(T, H) the raw ``hidden`` vector."""
    stage: IntArray
    """(T,) ``info['stage']`` when the observation was made."""
    actions: FloatArray
    """(T, 16) the expert's action at each timestep."""
    stage_names: tuple[str, ...]
    instructions: tuple[str, ...]
    """(T,) the instruction at each timestep."""
    chunk_steps: int
    """Length of the expert chunk compared by the audit."""
    n_arms: int = len(ARM_NAMES)

    def __post_init__(self) -> None:
        t = self.features.shape[0]
        shapes = {"features": self.features.shape, "hidden": self.hidden.shape,
                  "stage": self.stage.shape, "actions": self.actions.shape}
        if (t == 0 or self.features.ndim != 2 or self.hidden.shape[:1] != (t,)
                or self.hidden.ndim != 2 or self.stage.shape != (t,)
                or self.actions.shape != (t, ACTION_DIM) or len(self.instructions) != t):
            raise ConfigError(f"a trajectory needs T >= 1 rows everywhere and actions of "
                              f"size {ACTION_DIM}; got {shapes} and "
                              f"{len(self.instructions)} instructions")
        if self.chunk_steps < 1:
            raise ConfigError(f"chunk_steps must be >= 1, got {self.chunk_steps}")

    def __len__(self) -> int:
        return int(self.features.shape[0])

    def layout(self, with_hidden: bool) -> FeatureLayout:
        n_obj = (self.features.shape[1] - self.n_arms * PROPRIO_FIELDS - 1) // OBJECT_FIELDS
        return FeatureLayout(self.n_arms, n_obj, self.hidden.shape[1] if with_hidden else 0)

    def feature_matrix(self, with_hidden: bool) -> FloatArray:
        """(T, F) or (T, F + H) features in :meth:`layout` order."""
        return np.hstack([self.features, self.hidden]) if with_hidden else self.features

    def chunks(self) -> FloatArray:
        """(T, chunk_steps, 16): the next ``chunk_steps`` actions from each
        timestep, padded with the episode's last action."""
        t = np.arange(len(self))[:, None] + np.arange(self.chunk_steps)[None, :]
        return self.actions[np.minimum(t, len(self) - 1)]


def chunk_steps_for(control_hz: float, chunk_seconds: float) -> int:
    """``max(2, round(chunk_seconds * control_hz))``."""
    return max(2, round(chunk_seconds * control_hz))


def collect_expert_trajectories(
    task: str,
    seeds: Sequence[int],
    *,
    control_hz: float = 30,
    mode: str = "language",
    config: int | None = None,
    chunk_seconds: float = 0.5,
) -> list[Trajectory]:
    """Replay the noise-free scripted expert once per seed.

    ``config``, when given, is passed in the reset options
    (``{"config": config}``) for tasks with several configurations. An
    unknown task raises :class:`~ltbench.core.errors.UnknownNameError`.
    """
    import ltbench
    from ltbench.core.registry import task_id

    full_id = task_id(task)
    if chunk_seconds <= 0:
        raise ConfigError(f"chunk_seconds must be > 0, got {chunk_seconds}")
    env = ltbench.make(full_id, obs_mode="privileged", control_hz=control_hz, mode=mode)
    options = None if config is None else {"config": config}
    try:
        return [_expert_episode(env, full_id, int(seed), options,
                                chunk_steps_for(control_hz, chunk_seconds)) for seed in seeds]
    finally:
        env.close()


def _expert_episode(env: Any, task: str, seed: int, options: dict[str, Any] | None,
                    chunk_steps: int) -> Trajectory:
    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    features, hidden, stages, actions, instructions = [], [], [], [], []
    while True:
        action = np.asarray(base.expert_action(), dtype=np.float64)
        features.append(flatten_observation(obs, with_hidden=False))
        hidden.append(np.asarray(obs["hidden"], dtype=np.float64).ravel())
        stages.append(int(info["stage"]))
        actions.append(action)
        instructions.append(str(obs["instruction"]))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return Trajectory(
        task=task, seed=seed, features=np.stack(features), hidden=np.stack(hidden),
        stage=np.asarray(stages, dtype=np.int64), actions=np.stack(actions),
        stage_names=tuple(base.stage_names), instructions=tuple(instructions),
        chunk_steps=chunk_steps, n_arms=len(ARM_NAMES),
    )


# ---------------------------------------------------------------- matching rule
@dataclass(frozen=True)
class MatchResult:
    """The matching rule applied to rows of two feature arrays."""

    match: npt.NDArray[np.bool_]
    max_position_deviation_m: FloatArray
    max_angle_deviation_deg: FloatArray


def quaternion_angle_deg(q1: FloatArray, q2: FloatArray) -> FloatArray:
    """Rotation angle between quaternions (..., 4), in degrees.

    ``2 * acos(|q1 . q2|)`` for unit quaternions, computed in the stable form
    ``4 * atan2(|q1 - s q2|, |q1 + s q2|)`` with ``s = sign(q1 . q2)`` (the
    half-angle between the two 4D vectors, doubled twice); two
    zero quaternions (an unseen object) are 0 degrees apart, a zero and a
    non-zero one 180.
    """
    n1 = np.linalg.norm(q1, axis=-1, keepdims=True)
    n2 = np.linalg.norm(q2, axis=-1, keepdims=True)
    u1 = q1 / np.where(n1 > 0.5, n1, 1.0)
    u2 = q2 / np.where(n2 > 0.5, n2, 1.0)
    s = np.where(np.sum(u1 * u2, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    angle = 4.0 * np.arctan2(np.linalg.norm(u1 - s * u2, axis=-1),
                             np.linalg.norm(u1 + s * u2, axis=-1))
    zero1, zero2 = n1[..., 0] <= 0.5, n2[..., 0] <= 0.5
    angle = np.where(zero1 & zero2, 0.0, np.where(zero1 | zero2, np.pi, angle))
    return np.degrees(angle)


def match_features(a: FloatArray, b: FloatArray, layout: FeatureLayout) -> MatchResult:
    """The matching rule (module docstring) on rows of ``a`` and ``b`` (..., F).

    The instruction is not in the features: callers compare it separately.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.shape[-1] != layout.size:
        raise ConfigError(f"features must both have last size {layout.size}; "
                          f"got {a.shape} and {b.shape}")
    pts = layout.points
    point_dev = np.linalg.norm(a[..., pts] - b[..., pts], axis=-1)  # (..., k)
    opening_dev = np.abs(a[..., layout.openings] - b[..., layout.openings])
    position_dev = np.concatenate([point_dev, opening_dev], axis=-1).max(axis=-1)
    q = layout.quaternions
    angle_dev = quaternion_angle_deg(a[..., q], b[..., q]).max(axis=-1)
    flags_equal = np.all(a[..., layout.flags] == b[..., layout.flags], axis=-1)
    match = (position_dev <= POSITION_TOLERANCE_M) & (angle_dev <= ANGLE_TOLERANCE_DEG) \
        & flags_equal
    if layout.n_hidden:
        h = layout.hidden
        match &= np.all(np.abs(a[..., h] - b[..., h]) <= HIDDEN_TOLERANCE, axis=-1)
    return MatchResult(match, position_dev, angle_dev)


def chunk_difference(chunk_a: FloatArray, chunk_b: FloatArray) -> FloatArray:
    """Mean over steps of the L2 norm of the translation-part difference.

    ``chunk_a``, ``chunk_b``: (..., steps, 16) action chunks; returns (...).
    """
    d = chunk_a[..., TRANSLATION_INDICES] - chunk_b[..., TRANSLATION_INDICES]
    return np.asarray(np.linalg.norm(d, axis=-1).mean(axis=-1), dtype=np.float64)


# ----------------------------------------------------------------------- audit
@dataclass(frozen=True)
class MatchedPairs:
    """Every pair of timesteps whose observations match, over a set of
    trajectories, with the deviations and the expert chunk difference."""

    trajectory: IntArray
    """(P, 2) trajectory index of each side."""
    timestep: IntArray
    """(P, 2) timestep of each side."""
    stage: IntArray
    """(P, 2) stage index of each side."""
    max_position_deviation_m: FloatArray
    max_angle_deviation_deg: FloatArray
    action_difference: FloatArray

    def select(self, keep: npt.NDArray[np.bool_]) -> MatchedPairs:
        return MatchedPairs(self.trajectory[keep], self.timestep[keep], self.stage[keep],
                            self.max_position_deviation_m[keep],
                            self.max_angle_deviation_deg[keep], self.action_difference[keep])


def _prefilter_matrix(features: FloatArray, layout: FeatureLayout,
                      instruction_codes: IntArray) -> FloatArray:
    """Columns scaled so that a match implies a Chebyshev distance of at most
    ``POSITION_TOLERANCE_M``; quaternions are left to the full check."""
    cols = [features[:, layout.points.ravel()], features[:, layout.openings],
            features[:, layout.flags], instruction_codes[:, None].astype(np.float64)]
    if layout.n_hidden:
        cols.append(features[:, layout.hidden] * (POSITION_TOLERANCE_M / HIDDEN_TOLERANCE))
    return np.hstack(cols)


def matched_pairs(trajectories: Sequence[Trajectory], *, with_hidden: bool,
                  block: int = 200_000) -> MatchedPairs:
    """All pairs of timesteps (within or across trajectories) whose
    observations match by :func:`match_features` and whose instructions are
    identical.

    Candidates come from a k-d tree (Chebyshev radius 5 mm over positions,
    flags, instruction code and scaled hidden entries); each candidate is then
    checked in full, in blocks of ``block`` pairs.
    """
    if not trajectories:
        raise ConfigError("the audit needs at least one trajectory")
    if len({t.chunk_steps for t in trajectories}) != 1:
        raise ConfigError("trajectories must share one chunk length (same control_hz)")
    layout = trajectories[0].layout(with_hidden)
    feats = np.vstack([t.feature_matrix(with_hidden) for t in trajectories])
    if feats.shape[1] != layout.size:
        raise ConfigError("trajectories must come from one task (same observation layout)")
    chunks = np.vstack([t.chunks() for t in trajectories])  # (N, L, 16)
    traj_of = np.concatenate([np.full(len(t), k) for k, t in enumerate(trajectories)])
    time_of = np.concatenate([np.arange(len(t)) for t in trajectories])
    stage_of = np.concatenate([t.stage for t in trajectories])
    all_instructions = [s for t in trajectories for s in t.instructions]
    codes = {s: k for k, s in enumerate(sorted(set(all_instructions)))}
    instruction_codes = np.array([codes[s] for s in all_instructions], dtype=np.int64)

    tree = cKDTree(_prefilter_matrix(feats, layout, instruction_codes))
    candidates = tree.query_pairs(POSITION_TOLERANCE_M, p=np.inf, output_type="ndarray")
    candidates = np.asarray(candidates, dtype=np.int64).reshape(-1, 2)
    candidates = candidates[np.lexsort((candidates[:, 1], candidates[:, 0]))]

    kept, pos_dev, ang_dev, act_diff = [], [], [], []
    for start in range(0, len(candidates), block):
        c = candidates[start:start + block]
        m = match_features(feats[c[:, 0]], feats[c[:, 1]], layout)
        c = c[m.match]
        kept.append(c)
        pos_dev.append(m.max_position_deviation_m[m.match])
        ang_dev.append(m.max_angle_deviation_deg[m.match])
        act_diff.append(chunk_difference(chunks[c[:, 0]], chunks[c[:, 1]]))
    pairs = np.concatenate(kept) if kept else np.zeros((0, 2), dtype=np.int64)
    empty = np.zeros(0)
    return MatchedPairs(
        trajectory=traj_of[pairs], timestep=time_of[pairs], stage=stage_of[pairs],
        max_position_deviation_m=np.concatenate(pos_dev) if pos_dev else empty,
        max_angle_deviation_deg=np.concatenate(ang_dev) if ang_dev else empty,
        action_difference=np.concatenate(act_diff) if act_diff else empty,
    )


def stage_pair_key(stage_names: Sequence[str], s1: int, s2: int) -> str:
    """``"earlier|later"`` in stage order, e.g. ``"tap_b|press_button"``."""
    lo, hi = sorted((int(s1), int(s2)))
    return f"{stage_names[lo]}|{stage_names[hi]}"


def audit(trajectories: Sequence[Trajectory], *, with_hidden: bool,
          action_threshold: float = ACTION_THRESHOLD,
          max_points: int = MAX_LISTED_POINTS) -> dict[str, Any]:
    """Count the aliased decision points of expert trajectories (one task).

    A pair of timesteps is an aliased decision point when the observations
    match (:func:`match_features`, instruction identical, and with
    ``with_hidden`` the ``hidden`` vector too) while the expert chunks from
    the two timesteps differ by more than ``action_threshold``
    (:func:`chunk_difference`). All are counted; the ``max_points`` with the
    largest action difference are listed. Returns a JSON-able document.
    """
    if action_threshold < 0:
        raise ConfigError(f"action_threshold must be >= 0, got {action_threshold}")
    pairs = matched_pairs(trajectories, with_hidden=with_hidden)
    aliased = pairs.select(pairs.action_difference > action_threshold)
    names = trajectories[0].stage_names
    order = np.argsort(-aliased.action_difference, kind="stable")[:max_points]
    points = [
        {
            "stages": [names[aliased.stage[k, 0]], names[aliased.stage[k, 1]]],
            "seeds": [trajectories[aliased.trajectory[k, s]].seed for s in (0, 1)],
            "timesteps": [int(aliased.timestep[k, 0]), int(aliased.timestep[k, 1])],
            "max_position_deviation_m": float(aliased.max_position_deviation_m[k]),
            "max_angle_deviation_deg": float(aliased.max_angle_deviation_deg[k]),
            "action_difference": float(aliased.action_difference[k]),
        }
        for k in order
    ]
    stage_pairs = Counter(stage_pair_key(names, s1, s2) for s1, s2 in aliased.stage)
    distinct = {(int(tr), int(t)) for tr, t in zip(aliased.trajectory.ravel(),
                                                    aliased.timestep.ravel(), strict=True)}
    return {
        "task": trajectories[0].task,
        "with_hidden": bool(with_hidden),
        "aliased_decision_points": len(aliased.action_difference),
        "aliased_timesteps": len(distinct),
        "matching_pairs": len(pairs.action_difference),
        "points": points,
        "stage_pairs": dict(sorted(stage_pairs.items())),
        "episodes": len(trajectories),
        "timesteps": int(sum(len(t) for t in trajectories)),
        "action_threshold": float(action_threshold),
        "chunk_steps": int(trajectories[0].chunk_steps),
        "tolerances": {"position_m": POSITION_TOLERANCE_M, "angle_deg": ANGLE_TOLERANCE_DEG,
                       "hidden": HIDDEN_TOLERANCE},
    }


# ------------------------------------------------------------------ stage probe
LEAK_OFFSET_M = 0.002
"""The planted leak: pad B's z (for Relay) lowered 2 mm in the later stage."""
PROBE_L2 = 1e-2
"""L2 penalty of the probe's logistic regression (on standardised features)."""
PROBE_MIN_SCALE = 1e-9
"""Features that vary less than this over the training set (a parked arm's
floating-point noise) are left unscaled, so they count as constant."""


@dataclass(frozen=True)
class LogisticProbe:
    """L2-regularised logistic regression on standardised features.

    Fitted with L-BFGS from zero weights, so the same data give the same
    classifier. Classes are weighted to count equally.
    """

    mean: FloatArray
    scale: FloatArray
    weights: FloatArray
    bias: float

    @classmethod
    def fit(cls, x: FloatArray, y: npt.NDArray[np.bool_], l2: float = PROBE_L2) -> LogisticProbe:
        if y.all() or not y.any():
            raise ConfigError("the probe needs training samples of both stages")
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        scale = np.where(std > PROBE_MIN_SCALE, std, 1.0)
        z = (x - mean) / scale  # (N, F)
        target = y.astype(np.float64)
        w_pos, w_neg = 0.5 / target.mean(), 0.5 / (1.0 - target.mean())
        sample_w = np.where(y, w_pos, w_neg) / len(y)

        def loss(theta: FloatArray) -> tuple[float, FloatArray]:
            w, b = theta[:-1], theta[-1]
            logits = z @ w + b
            # log(1 + exp(-s * logit)) with s = +-1, computed stably
            signed = np.where(y, logits, -logits)
            nll = np.logaddexp(0.0, -signed)
            p = 0.5 * (1.0 + np.tanh(0.5 * logits))  # sigmoid
            residual = sample_w * (p - target)
            value = float(sample_w @ nll + 0.5 * l2 * w @ w)
            grad = np.concatenate([z.T @ residual + l2 * w, [residual.sum()]])
            return value, grad

        theta0 = np.zeros(z.shape[1] + 1)
        res = minimize(loss, theta0, jac=True, method="L-BFGS-B",
                       options={"maxiter": 2000, "gtol": 1e-10})
        return cls(mean, scale, res.x[:-1].copy(), float(res.x[-1]))

    def predict(self, x: FloatArray) -> npt.NDArray[np.bool_]:
        logits = ((x - self.mean) / self.scale) @ self.weights + self.bias
        return np.asarray(logits > 0)


def fill_unseen(x: FloatArray, layout: FeatureLayout,
                fill: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """Replace the zero pose of every unseen object by a fixed pose.

    An unseen object reports zeros with ``visible = 0``; those zeros would
    dominate the spread of its coordinates and hide millimetre differences
    from a standardised linear probe. Putting the mean seen pose there
    instead (``fill``: (n_objects, 7), computed from ``x`` when ``None``)
    keeps exactly the same information, since the flag still says which.
    """
    x = x.copy()
    seen = [x[:, layout.object_column(i, OBJECT_FIELDS - 1)] == 1.0
            for i in range(layout.n_objects)]
    cols = [[layout.object_column(i, c) for c in range(OBJECT_FIELDS - 1)]
            for i in range(layout.n_objects)]
    if fill is None:
        fill = np.array([x[seen[i]][:, cols[i]].mean(axis=0) if seen[i].any()
                         else np.zeros(OBJECT_FIELDS - 1) for i in range(layout.n_objects)])
    for i in range(layout.n_objects):
        x[np.ix_(~seen[i], cols[i])] = fill[i]
    return x, fill


def _balanced(indices_a: IntArray, indices_b: IntArray) -> tuple[IntArray, IntArray]:
    """Subsample the larger class, evenly spaced, to the smaller one's size."""
    n = min(len(indices_a), len(indices_b))

    def pick(ix: IntArray) -> IntArray:
        if n == 0:
            return ix[:0]
        return ix[np.round(np.linspace(0, len(ix) - 1, n)).astype(np.int64)]

    return pick(indices_a), pick(indices_b)


def _test_points(trajectories: Sequence[Trajectory], pairs: MatchedPairs, a: int,
                 b: int) -> tuple[IntArray, IntArray]:
    """Global row indices of the timesteps of stage ``a`` and of stage ``b``
    that appear in a matching pair whose stages are ``{a, b}``."""
    offsets = np.cumsum([0] + [len(t) for t in trajectories])[:-1]
    rows = offsets[pairs.trajectory] + pairs.timestep  # (P, 2)
    across = ((pairs.stage[:, 0] == a) & (pairs.stage[:, 1] == b)) | (
        (pairs.stage[:, 0] == b) & (pairs.stage[:, 1] == a))
    rows, stages = rows[across].ravel(), pairs.stage[across].ravel()
    return np.unique(rows[stages == a]), np.unique(rows[stages == b])


def plant_leak(features: FloatArray, stage: IntArray, *, layout: FeatureLayout,
               object_index: int, coordinate: int, stage_index: int,
               offset_m: float) -> FloatArray:
    """A copy of ``features`` (T, F) with one object coordinate lowered by
    ``offset_m`` at every timestep of stage ``stage_index`` where the object
    is visible (a leak lives in what is observed)."""
    x = features.copy()
    seen = x[:, layout.object_column(object_index, OBJECT_FIELDS - 1)] == 1.0
    x[(stage == stage_index) & seen, layout.object_column(object_index, coordinate)] -= offset_m
    return x


def _probe_accuracy(x_fit: FloatArray, y_fit: npt.NDArray[np.bool_], x_test: FloatArray,
                    y_test: npt.NDArray[np.bool_], layout: FeatureLayout) -> float:
    x_fit, fill = fill_unseen(x_fit, layout)
    x_test, _ = fill_unseen(x_test, layout, fill)
    probe = LogisticProbe.fit(x_fit, y_fit)
    return float(np.mean(probe.predict(x_test) == y_test))


def probe_trajectories(
    train: Sequence[Trajectory],
    test: Sequence[Trajectory],
    *,
    stage_pairs: Sequence[tuple[str, str]],
    leak: tuple[int, int],
    leak_offset_m: float = LEAK_OFFSET_M,
) -> dict[str, Any]:
    """:func:`probe_stage` on trajectories already collected.

    ``leak`` is ``(object index, coordinate)`` of the planted leak.
    """
    if not train or not test:
        raise ConfigError("the stage probe needs train and test trajectories")
    names = train[0].stage_names
    layout = train[0].layout(with_hidden=False)
    pairs = matched_pairs(test, with_hidden=False)
    x_fit, h_fit, s_fit = (np.vstack([t.features for t in train]),
                           np.vstack([t.hidden for t in train]),
                           np.concatenate([t.stage for t in train]))
    x_test, h_test, s_test = (np.vstack([t.features for t in test]),
                              np.vstack([t.hidden for t in test]),
                              np.concatenate([t.stage for t in test]))
    results: list[dict[str, Any]] = []
    for name_a, name_b in stage_pairs:
        a, b = names.index(name_a), names.index(name_b)
        rows_a, rows_b = _balanced(*_test_points(test, pairs, a, b))
        entry: dict[str, Any] = {"stages": [name_a, name_b], "n_test": len(rows_a) + len(rows_b),
                                 "accuracy": None, "accuracy_with_hidden": None,
                                 "accuracy_planted_leak": None}
        results.append(entry)
        if not len(rows_a):
            continue
        fit = np.flatnonzero((s_fit == a) | (s_fit == b))
        rows = np.concatenate([rows_a, rows_b])
        y_fit, y_test = s_fit[fit] == b, s_test[rows] == b
        entry["accuracy"] = _probe_accuracy(x_fit[fit], y_fit, x_test[rows], y_test, layout)
        entry["accuracy_with_hidden"] = _probe_accuracy(
            np.hstack([x_fit, h_fit])[fit], y_fit, np.hstack([x_test, h_test])[rows], y_test,
            layout)
        leaked_fit, leaked_test = (
            plant_leak(x, s, layout=layout, object_index=leak[0], coordinate=leak[1],
                       stage_index=b, offset_m=leak_offset_m)
            for x, s in ((x_fit, s_fit), (x_test, s_test))
        )
        entry["accuracy_planted_leak"] = _probe_accuracy(
            leaked_fit[fit], y_fit, leaked_test[rows], y_test, layout)

    scored = [r for r in results if r["n_test"]]
    summary = {
        key: float(np.mean([r[key] for r in scored])) if scored else None
        for key in ("accuracy", "accuracy_with_hidden", "accuracy_planted_leak")
    }
    return {"task": train[0].task, "pairs": results, **summary,
            "train_episodes": len(train), "test_episodes": len(test),
            "leak_offset_m": float(leak_offset_m)}


def probe_stage(
    task: str,
    *,
    train_seeds: Sequence[int],
    test_seeds: Sequence[int],
    control_hz: float = 30,
    leak_offset_m: float = LEAK_OFFSET_M,
    mode: str = "language",
) -> dict[str, Any]:
    """The stage probe of DESIGN 3.2 over the task's ``aliased_stage_pairs``.

    For each aliased pair ``(a, b)`` a :class:`LogisticProbe` is trained on
    every single observation of the train-seed expert episodes whose stage is
    ``a`` or ``b``, and tested on the test-seed episodes at the timesteps of
    stages ``a`` and ``b`` whose observations match one of the other stage
    (:func:`matched_pairs`, without ``hidden``: the aliased points of that
    stage pair), the two classes balanced by evenly spaced subsampling.
    Unseen objects' zero poses are replaced by a fixed pose first
    (:func:`fill_unseen`). Three conditions:

    - ``accuracy``: the plain observation;
    - ``accuracy_with_hidden``: ``hidden`` appended;
    - ``accuracy_planted_leak``: the plain observation with the task's
      ``leak_object`` coordinate lowered by ``leak_offset_m`` in stage ``b``
      (:func:`plant_leak`), in training and test alike.

    A pair without test points reports ``n_test = 0`` and ``None``
    accuracies, and is left out of the means. An unknown task raises
    :class:`~ltbench.core.errors.UnknownNameError`.
    """
    from ltbench.core.registry import load_attr, task_spec

    env_cls = load_attr(task_spec(task).entry_point)
    if not hasattr(env_cls, "aliased_stage_pairs") or not hasattr(env_cls, "leak_object"):
        raise ConfigError(f"{task} declares no aliased_stage_pairs and leak_object to probe")
    leak_name, leak_coordinate = env_cls.leak_object
    train = collect_expert_trajectories(task, train_seeds, control_hz=control_hz, mode=mode)
    test = collect_expert_trajectories(task, test_seeds, control_hz=control_hz, mode=mode)
    return probe_trajectories(
        train, test, stage_pairs=env_cls.aliased_stage_pairs,
        leak=(env_cls.object_names.index(leak_name), int(leak_coordinate)),
        leak_offset_m=leak_offset_m,
    )
