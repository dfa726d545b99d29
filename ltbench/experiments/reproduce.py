"""``ltbench reproduce``: the paper's experiments as sweeps, scaled by a preset.

``ltbench reproduce EXPERIMENT --preset tiny|small|paper --out DIR`` runs the
experiment's sweeps (:mod:`ltbench.experiments.sweep`) into ``DIR/results.csv``, writes
the report (:func:`ltbench.reporting.report.make_report`) into ``DIR/report``, and
prints the paper's numbers (``ltbench/paper_numbers.json``, each with the
line of ``robottt.tex`` it comes from) beside ours, also written to
``DIR/paper_comparison.md``. A rerun resumes: finished episodes are kept,
cached checkpoints reused.

Experiments (policies x contexts x ..., scaled by the preset; ``--tasks``
narrows any of them):

- ``scaling``: RoboTTT and GDN at each of the preset's context lengths;
  single_step and history as references, oracle_stage and expert as upper
  references, random as chance.
- ``main``: RoboTTT and GDN at the preset's post-training context against
  single_step and history trained to a matched compute budget (the same
  timesteps per batch, ``ltbench.learning.pipeline.TrainPlan.timesteps``), with
  the expert and random as references.
- ``one_shot``: RoboTTT and GDN trained on one-shot episodes (the
  demonstration phase is context, its loss masked) of the training
  configurations, scored on the test configurations in ``one_shot`` mode.
- ``perturbation``: the four policies co-trained on expert episodes pooled
  with perturbed ones, scored with each of the task's perturbations
  (recoveries in the report).
- ``dagger``: base policies, a DAgger pool collected with two of them
  (RoboTTT and single_step as the drivers, the expert correcting), then
  each policy fine-tuned on the pool as standard DAgger (corrections
  only), on full trajectories, and (sequence policies) by DAgger
  Distillation.
- ``ablations``: RoboTTT without sequence action forcing, with a linear
  fast model, with state tokens only and with action tokens (no
  registers), and single_step with registers, beside RoboTTT and
  single_step.

What the training code cannot express yet is left out and said so: every
run prints its gaps and ``paper_comparison.md`` lists them (arms that need
``train_policy`` options it does not take are named there).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.experiments.sweep.run import SweepResult, run_sweep
from ltbench.experiments.sweep.spec import (
    DataSpec,
    SweepSpec,
    Variant,
    probe_available,
    train_policy_options,
)
from ltbench.experiments.sweep.versions import code_version

EXPERIMENTS = ("main", "scaling", "one_shot", "perturbation", "dagger", "ablations")
PAPER_NUMBERS = Path(__file__).with_name("paper_numbers.json")
PAPER_TASK = "PupGoCar-v0"
"""The task of the paper's perturbation, DAgger and ablation experiments."""
SEQUENCE = ("robottt", "gdn")
BASELINES = ("single_step", "history")
DAGGER_DRIVERS = ("robottt", "single_step")
"""The paper's two DAgger base policies (RoboTTT and GR00T N1.7)."""
REPRODUCE_STEPS = {"tiny": 1000}
"""Training steps of every cell of ``ltbench reproduce`` at a preset named
here, unless ``--steps`` says otherwise (others train their preset's plan,
``ltbench.learning.pipeline.PLANS``). ``tiny`` is a smoke test that must finish the
scaling experiment (ten trained cells) in 20 minutes on a 2-core CPU, so it
trains 1,000 of the tiny plan's 2,400 steps: RoboTTT from its single-step
base at context 64 then completed 16 of 20 Relay episodes (seed 0, 3.3
minutes of training on one thread), against 20 of 20 after 2,400."""


@dataclass(frozen=True)
class Overrides:
    """Shrinks an experiment (tests, smoke runs): each ``None`` keeps the preset's."""

    steps: int | None = None
    episodes: int | None = None
    policies: tuple[str, ...] | None = None
    """Run only these of the experiment's policies (``make demo``: GDN and
    single-step of the scaling experiment)."""
    demo_episodes: int | None = None
    context_lengths: tuple[int, ...] | None = None
    train_seeds: tuple[int, ...] | None = None
    probe: bool | None = None
    """Run the memory probe on every checkpoint (default: when
    ``ltbench.evaluation.probe`` is there)."""
    probe_episodes: int | None = None
    """Held-out expert episodes per memory probe (default: the probe's)."""
    dagger_episodes: int | None = None
    """DAgger episodes per driving policy (default: a sixth of the preset's
    demonstrations, 10 at tiny; the paper collected 50 each)."""


@dataclass
class Setup:
    """What an experiment builder gets: the preset, tasks, overrides, and a
    ``run`` that runs one sweep into the experiment's folder."""

    experiment: str
    preset: str
    tasks: tuple[str, ...] | None
    overrides: Overrides
    run: Callable[[SweepSpec], SweepResult]
    cache: Path
    gaps: list[str] = field(default_factory=list)
    dry: bool = False
    """A dry run (:func:`reproduce_dry_run`): ``run`` only lists the cells."""

    def spec(self, policies: Sequence[str], tasks: Sequence[str], **kwargs: Any) -> SweepSpec:
        """A sweep with the overrides applied."""
        o = self.overrides
        if o.policies is not None:
            unknown = sorted(set(o.policies) - set(policies))
            if unknown:
                self.gaps.append(f"policies {unknown} are not part of this sweep of "
                                 f"{self.experiment}; not run")
            kept = [p for p in policies if p in o.policies]
            if not kept:
                raise ConfigError(f"{self.experiment}: none of the policies {list(o.policies)} "
                                  f"is part of it")
            variants = kwargs.get("variants", {})
            parents = [variants[p].init for p in kept if p in variants and variants[p].init]
            policies = [p for p in policies if p in kept or p in parents]  # bases stay
        data = kwargs.pop("data", DataSpec())
        if o.demo_episodes is not None:
            data = replace(data, episodes=o.demo_episodes,
                           perturbed=o.demo_episodes if data.hooks else None)
        if o.context_lengths is not None and "context_lengths" not in kwargs:
            kwargs["context_lengths"] = o.context_lengths
        if o.train_seeds is not None:
            kwargs["train_seeds"] = o.train_seeds
        steps = o.steps if o.steps is not None else REPRODUCE_STEPS.get(self.preset)
        return SweepSpec(policies=tuple(policies), tasks=tuple(tasks), preset=self.preset,
                         steps=steps, episodes=o.episodes, data=data,
                         probe=probe_available() if o.probe is None else o.probe,
                         probe_episodes=o.probe_episodes, **kwargs)

    def post_context(self) -> int:
        from ltbench.core.presets import preset

        post = preset(self.preset).post_training_context
        lengths = self.overrides.context_lengths
        return post if lengths is None or post in lengths else max(lengths)

    def default_tasks(self, *, paper_task: bool = False, mode: str | None = None,
                      hooks: bool = False) -> tuple[str, ...]:
        """The preset's tasks (``tiny``: Relay only), or ``--tasks``; for one
        experiment of the paper's ``PupGoCar-v0`` alone, where registered."""
        from ltbench.core.presets import preset
        from ltbench.core.registry import task_specs

        registered = {s.id.removeprefix("ltbench/"): s for s in task_specs().values()}
        if self.tasks is not None:
            chosen = list(self.tasks)
        elif self.preset == "tiny":
            chosen = ["Relay-v0"]
        elif paper_task and PAPER_TASK in registered:
            chosen = [PAPER_TASK]
        else:
            keys = [k.partition("/")[0] for k in preset(self.preset).eval_episodes]
            chosen = list(dict.fromkeys(k for k in keys if k in registered))
            missing = sorted({k for k in keys if k not in registered})
            if missing:
                self.gaps.append(f"tasks {missing} are not registered yet; not run")
        if mode is not None:
            chosen = self._with_mode(chosen, registered, mode)
        if hooks:
            chosen = [t for t in chosen if registered[_short(t)].hooks]
        if not chosen:
            raise ConfigError(f"{self.experiment}: none of the tasks "
                              f"{list(self.tasks or registered)} fit this experiment")
        return tuple(chosen)

    def _with_mode(self, chosen: list[str], registered: Mapping[str, Any],
                   mode: str) -> list[str]:
        fit = [t for t in chosen if mode in registered[_short(t)].modes]
        if not fit and self.tasks is None:
            fit = sorted(k for k, s in registered.items() if mode in s.modes)
            self.gaps.append(f"{mode}: {chosen} have no {mode} mode; run on {fit} instead")
        return fit

    def supported(self, variants: Sequence[Variant]) -> list[Variant]:
        """The variants ``train_policy`` can train here; the rest become gaps."""
        have = train_policy_options()
        keep = []
        for v in variants:
            missing = sorted(set(v.training_options()) - have)
            if missing:
                self.gaps.append(f"{v.name}: not run; needs "
                                 "ltbench.learning.pipeline.train_policy to "
                                 f"take {missing} ({_describe(v)})")
            else:
                keep.append(v)
        return keep


def _short(task: str) -> str:
    return task.removeprefix("ltbench/")


def _describe(v: Variant) -> str:
    return ", ".join(f"{k}={dict(d)}" for k, d in v.training_options().items())


# ------------------------------------------------------------ experiments
TRAINING_GAPS = (
    "pretraining and post-training are one stage per task: train_policy trains every "
    "parameter with a cosine schedule, so neither the task mixture, the temporal-only "
    "pretraining with warmup-stable-decay nor the context curriculum is run",
)


def base_variants(preset_name: str) -> dict[str, Variant]:
    """RoboTTT as the paper trains it: initialised from a trained single-step
    model with the same token set (``single_step+registers``, trained once per
    task and seed), then trained with its TTT layers. Measured at ``tiny`` on
    Relay (context 64, 20 episodes, 2,400 steps, seed 0): from scratch 10/20
    (commit ``noise``), from the single-step base 20/20."""
    from ltbench.core.presets import preset

    registers = preset(preset_name).registers
    return {"single_step+registers": Variant("single_step+registers", "single_step",
                                             model={"registers": registers}),
            "robottt": Variant("robottt", "robottt", init="single_step+registers")}


def _scaling(s: Setup) -> None:
    tasks = s.default_tasks()
    s.gaps.extend(TRAINING_GAPS)
    post = None
    if s.preset != "tiny":
        from ltbench.core.presets import preset

        post = preset(s.preset).post_training_context
    else:
        s.gaps.append("tiny: each sequence policy is trained at its context length and "
                      "scored as trained (no post-training stage), so the curve's axis is "
                      "the training context")
    variants = base_variants(s.preset)
    policies = [*SEQUENCE, *variants, *BASELINES, "oracle_stage", "expert", "random"]
    s.run(s.spec(list(dict.fromkeys(policies)), tasks, post_training_context=post,
                 variants=variants))


def _main(s: Setup) -> None:
    tasks = s.default_tasks()
    s.gaps.extend(TRAINING_GAPS)
    variants = base_variants(s.preset)
    policies = [*SEQUENCE, *variants, *BASELINES, "expert", "random"]
    s.run(s.spec(list(dict.fromkeys(policies)), tasks, context_lengths=(s.post_context(),),
                 variants=variants))


def _one_shot(s: Setup) -> None:
    from ltbench.core.presets import preset

    tasks = s.default_tasks(mode="one_shot")
    s.gaps.extend(TRAINING_GAPS)
    p = preset(s.preset)
    longest = max(s.overrides.context_lengths or p.context_lengths)
    s.gaps.append("one_shot: trained on one-shot episodes (the scripted hand's demonstration, "
                  "then the expert's assembly, in one episode, the demonstration's loss "
                  "masked), not on separately recorded videos paired with robot episodes "
                  "(ltbench train --pair-video does that)")
    s.gaps.append("one_shot: the demonstrations are noise-free (with the preset's noise the "
                  "5 Hz Circuit expert timed out in 2 of 2 one-shot episodes)")
    s.run(s.spec(SEQUENCE, tasks, modes=("one_shot",), context_lengths=(longest,),
                 data=DataSpec(kind="one_shot"), split="test"))


def _perturbation(s: Setup) -> None:
    from ltbench.core.registry import task_spec

    tasks = s.default_tasks(paper_task=True, hooks=True)
    s.gaps.extend(TRAINING_GAPS)
    s.gaps.append("perturbation: perturbed expert episodes are a quarter of the "
                  "demonstrations (the paper: 30 minutes of perturbation data); a recovery "
                  "counts only where the perturbation fired, i.e. where the policy reached "
                  "the stage the hook waits for")
    if PAPER_TASK not in map(_short, tasks):
        s.gaps.append(f"perturbation: run on {[_short(t) for t in tasks]} with their hooks, "
                      f"not {PAPER_TASK}'s roof and tire removal")
    for task in tasks:
        hooks = task_spec(task).hooks
        s.run(s.spec([*SEQUENCE, *BASELINES, "expert"], [task], perturbations=hooks,
                     context_lengths=(s.post_context(),),
                     data=DataSpec(kind="expert+perturbations", hooks=tuple(hooks))))


def _ablations(s: Setup) -> None:
    from ltbench.core.presets import preset

    tasks = s.default_tasks(paper_task=True)
    s.gaps.extend(TRAINING_GAPS)
    registers = preset(s.preset).registers
    variants = s.supported([
        Variant("robottt/no_seq_action_forcing", "robottt", train_options={"shared_tau": True}),
        Variant("robottt/ttt_linear", "robottt", model={"temporal": "ttt-linear-all"}),
        Variant("robottt/state_tokens", "robottt",
                model={"temporal": "ttt-mlp-state", "registers": 0}),
        Variant("robottt/+action_tokens", "robottt",
                model={"temporal": "ttt-mlp-state+action", "registers": 0}),
        Variant("single_step+registers", "single_step", model={"registers": registers}),
    ])
    labels = ["robottt", "single_step", *(v.name for v in variants)]
    s.run(s.spec(labels, tasks, context_lengths=(s.post_context(),),
                 variants={v.name: v for v in variants}))


def _dagger(s: Setup) -> None:
    from ltbench.learning.pipeline import PLANS

    tasks = s.default_tasks(paper_task=True)
    s.gaps.extend(TRAINING_GAPS)
    post = s.post_context()
    base = s.spec([*SEQUENCE, *BASELINES], tasks, context_lengths=(post,))
    s.run(base)
    if s.dry:
        s.gaps.append("dry run: the DAgger arms train on pools their base cells' checkpoints "
                      "drive; they are not listed")
        return
    n = s.overrides.dagger_episodes or max(2, PLANS[s.preset].episodes // 6)
    arms: list[Variant] = []
    for task in tasks:
        pool = dagger_pool(base, task, n, s.cache)
        for policy in (*SEQUENCE, *BASELINES):
            data = DataSpec(kind="path", path=str(pool))
            arms += [
                Variant(f"{policy}+dagger", policy, init=policy, data=data,
                        loader_options={"mode": "dagger_standard"}),
                Variant(f"{policy}+full_trajectories", policy, init=policy, data=data),
            ]
            if policy in SEQUENCE:
                arms.append(Variant(f"{policy}+dagger_distillation", policy, init=policy,
                                    data=data, loader_options={"mode": "distillation"}))
        arms = s.supported(arms)
        variants = {v.name: v for v in arms}
        s.run(replace(base, tasks=(task,), policies=(*base.policies, *variants),
                      variants=variants))
    s.gaps.append(f"dagger: {n} DAgger episodes per driving policy (the paper: 50), "
                  "corrections by the scripted expert under the default intervention rule")


def dagger_pool(base: SweepSpec, task: str, episodes: int, cache: Path) -> Path:
    """The DAgger pool of ``task``: ``episodes`` driven by each of
    :data:`DAGGER_DRIVERS` (their checkpoints from ``base``), merged."""
    from ltbench.core.policy import FIXED_CONTEXT
    from ltbench.core.presets import preset
    from ltbench.core.registry import task_id
    from ltbench.data.collect import CollectConfig, collect
    from ltbench.data.merge import merge_datasets
    from ltbench.experiments.sweep.cache import ensure_trained
    from ltbench.learning.pipeline import DATA_OBS_MODE

    p = preset(base.preset)
    full = task_id(task)
    parts, keys = [], []
    for policy in DAGGER_DRIVERS:
        v = base.variant(policy)
        length = FIXED_CONTEXT.get(policy) or base.context_lengths[0]
        training = base.training(v, full, length, (base.train_seeds or (0,))[0])
        checkpoint, _ = ensure_trained(training, cache / "checkpoints")
        keys.append(training.key())
        report = collect(CollectConfig(
            task=full, episodes=episodes, out=str(cache / "datasets" / f"dagger-{training.key()}"
                                                  f"-n{episodes}"),
            kind="dagger", seed=500_000, obs_mode=DATA_OBS_MODE, control_hz=p.control_hz,
            policy=policy, checkpoint=str(checkpoint)))
        parts.append(Path(report.path))
    root = cache / "datasets" / f"dagger-pool-{'-'.join(keys)}-n{episodes}"
    existing = sorted(root.glob("ltbench/*/dagger-pool-*"))
    return existing[0] if existing else merge_datasets(parts, root, name="dagger-pool")


BUILDERS: dict[str, Callable[[Setup], None]] = {
    "main": _main, "scaling": _scaling, "one_shot": _one_shot,
    "perturbation": _perturbation, "dagger": _dagger, "ablations": _ablations,
}


# ------------------------------------------------------- the paper's numbers
@cache
def paper_numbers() -> dict[str, Any]:
    """``paper_numbers.json``: per experiment, the paper's values with their lines."""
    doc: dict[str, Any] = json.loads(PAPER_NUMBERS.read_text())
    return doc


@dataclass(frozen=True)
class Comparison:
    what: str
    policy: str
    task: str
    paper: str
    line: int
    ours: str
    where: str

    def markdown(self) -> str:
        cells = [self.what, self.policy, self.task, self.paper, str(self.line), self.ours,
                 self.where]
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"


def _paper_value(entry: Mapping[str, Any]) -> str:
    if "score" in entry:
        return f"{entry['score']:.3f}"
    if "relative" in entry:
        return f"{entry['relative']:+.0%}"
    return f"{entry['k']}/{entry['n']}"


def _our_context(entry: Mapping[str, Any], lengths: set[int], post: int) -> int | None:
    """Ours beside a paper value at a context length: the same length, else by
    role (the paper's longest: ours; its post-training context: ours)."""
    want = entry.get("context_length")
    if want is None or not lengths:
        return None
    if want in lengths:
        return int(want)
    role = entry.get("context_role")
    if role == "longest":
        return max(lengths)
    if role == "post_training":
        return post if post in lengths else min(lengths, key=lambda x: abs(x - post))
    return None


def _groups(summaries: Sequence[Any], entry: Mapping[str, Any], post: int,
            stand_in: bool = False) -> list[Any]:
    """Our groups matching a paper entry (policy, mode, perturbation, task,
    context). With ``stand_in`` (the tiny preset, which runs Relay only) a
    task the paper names but we did not run is stood in for by the tasks we
    ran; otherwise it has no groups."""
    mode = entry.get("mode", "language")
    pert = entry.get("perturbation", "")
    mine = [s for s in summaries if s.key.policy == entry["policy"] and s.key.mode == mode]
    chosen = [s for s in mine if s.key.perturbation == pert]
    if not chosen and pert:  # the paper's hook is another task's: ours, whichever fired
        chosen = [s for s in mine if s.key.perturbation]
    task = entry.get("task")
    if task not in (None, "mean"):
        same = [s for s in chosen if _short(s.key.task) == task]
        chosen = same or (chosen if stand_in else [])
    length = _our_context(entry, {s.key.context_length for s in chosen}, post)
    if length is not None:
        chosen = [s for s in chosen if s.key.context_length == length]
    elif len({s.key.context_length for s in chosen}) > 1:
        longest = max(s.key.context_length for s in chosen)
        chosen = [s for s in chosen if s.key.context_length == longest]
    return chosen


def _mean_score(groups: Sequence[Any]) -> float | None:
    return sum(g.score.mean for g in groups) / len(groups) if groups else None


def _ours(summaries: Sequence[Any], entry: Mapping[str, Any], post: int,
          stand_in: bool = False) -> tuple[str, str]:
    groups = _groups(summaries, entry, post, stand_in)
    if not groups:
        return "not run", ""
    where = ", ".join(sorted({f"{_short(g.key.task)} L={g.key.context_length}"
                              + (f" {g.key.perturbation}" if g.key.perturbation else "")
                              for g in groups}))
    if entry.get("task") not in (None, "mean") and any(
            _short(g.key.task) != entry["task"] for g in groups):
        where += f" (standing in for {entry['task']})"
    if "relative" in entry:
        against = {**entry, "policy": entry["baseline"]}
        if "baseline_context_length" in entry:
            against.update(context_length=entry["baseline_context_length"],
                           context_role=entry.get("baseline_context_role"))
        base = _mean_score(_groups(summaries, against, post, stand_in))
        mine = _mean_score(groups)
        if base is None or mine is None:
            return f"{entry['baseline']} not run", where
        if base == 0:
            return f"{entry['baseline']} scored 0", where
        return f"{mine / base - 1:+.0%}", where + f" vs {entry['baseline']}"
    if "score" in entry:
        value = _mean_score(groups)
        return ("nan" if value is None or math.isnan(value) else f"{value:.3f}"), where
    if entry.get("metric") == "recoveries":
        return f"{sum(g.recovered for g in groups)}/{sum(g.fired for g in groups)}", where
    return f"{sum(g.successes for g in groups)}/{sum(g.episodes for g in groups)}", where


def compare(experiment: str, summaries: Sequence[Any], preset_name: str) -> list[Comparison]:
    """The paper's values of ``experiment`` beside ours (ours ``not run`` where
    we have no group of that policy and task; at ``tiny``, whose experiments
    run Relay only, Relay stands in for the paper's tasks and says so)."""
    from ltbench.core.presets import preset

    post = preset(preset_name).post_training_context
    rows = []
    for entry in paper_numbers()["experiments"].get(experiment, []):
        ours, where = _ours(summaries, entry, post, stand_in=preset_name == "tiny")
        rows.append(Comparison(entry["what"], entry["policy"], str(entry.get("task", "")),
                               _paper_value(entry), int(entry["line"]), ours, where))
    return rows


def render_comparison(experiment: str, preset_name: str, rows: Sequence[Comparison],
                      gaps: Sequence[str]) -> str:
    lines = [f"# {experiment}: the paper beside ltbench ({preset_name} preset)", "",
             f"Paper values from `{paper_numbers()['source']}` (line numbers); ours from "
             "`results.csv` (mean score, or k/n).", "",
             "| what | policy | task | paper | line | ours | ours from |",
             "|---|---|---|---|---|---|---|", *(r.markdown() for r in rows)]
    if gaps:
        lines += ["", "Differences from the paper's protocol:", *(f"- {g}" for g in gaps)]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ driver
@dataclass(frozen=True)
class ReproduceResult:
    out: Path
    results: Path
    report: Path
    files: dict[str, Path]
    comparison: list[Comparison]
    gaps: list[str]
    failed: list[str]


def reproduce(experiment: str, preset_name: str, out: str | Path, *,
              tasks: Sequence[str] | None = None, overrides: Overrides | None = None,
              backend: str = "local", workers: int = 2, address: str | None = None,
              cache: str | None = None, progress: bool = True,
              log: Callable[[str], None] | None = None) -> ReproduceResult:
    """Run ``experiment`` at ``preset_name`` into ``out``; report and compare."""
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import cache_root
    from ltbench.reporting.report import make_report

    if experiment not in BUILDERS:
        from ltbench.core.errors import UnknownNameError

        raise UnknownNameError("experiment", experiment, BUILDERS)
    preset(preset_name)
    folder = Path(out)
    root = Path(cache).resolve() if cache else cache_root().resolve()
    failed: list[str] = []

    def run(spec: SweepSpec) -> SweepResult:
        # an experiment's sweeps share its folder (checked once, above)
        result = run_sweep(spec, folder, backend=backend, workers=workers, address=address,
                           cache=str(root), progress=progress, log=log, check_spec=False)
        failed.extend(result.failed)
        return result

    check_experiment_folder(folder, experiment, preset_name, tasks, overrides or Overrides())
    setup = Setup(experiment, preset_name, None if tasks is None else tuple(tasks),
                  overrides or Overrides(), run, root)
    BUILDERS[experiment](setup)
    if not probe_available():
        setup.gaps.append("the memory probe (ltbench.evaluation.probe) is not available: no probe "
                          "accuracies")
    results = folder / "results.csv"
    report = make_report([results], folder / "report", preset=preset_name)
    rows = compare(experiment, report.summaries, preset_name)
    gaps = list(dict.fromkeys(setup.gaps))
    from ltbench.reporting.probe_plots import plot_probes, probe_rows, render_probes

    probes = probe_rows(folder)
    text = render_comparison(experiment, preset_name, rows, gaps)
    files = {**report.files, "comparison": folder / "paper_comparison.md",
             "results": results}
    if probes:
        text += "\n" + render_probes(probes)
        files["probe_scaling_png"], files["probe_scaling_svg"] = plot_probes(
            probes, preset_name, folder / "report" / "probe_scaling")
    files["comparison"].write_text(text)
    (folder / "reproduce.json").write_text(json.dumps(
        {"experiment": experiment, "preset": preset_name, "code_version": code_version(),
         "gaps": gaps, "failed": failed, "files": {k: str(v) for k, v in files.items()}},
        indent=1))
    return ReproduceResult(folder, results, folder / "report", files, rows, gaps, failed)


def check_experiment_folder(folder: Path, experiment: str, preset_name: str,
                            tasks: Sequence[str] | None, overrides: Overrides) -> None:
    """Refuse a folder that holds another experiment's, preset's or
    overrides' rows; the first run writes ``experiment.json`` there."""
    from dataclasses import asdict

    ident = json.loads(json.dumps({"experiment": experiment, "preset": preset_name,
                                   "tasks": None if tasks is None else list(tasks),
                                   "overrides": asdict(overrides)}, default=str))
    path = folder / "experiment.json"
    if path.exists():
        old = json.loads(path.read_text())
        differ = sorted(k for k in set(old) | set(ident) if old.get(k) != ident.get(k))
        if differ:
            shown = ", ".join(f"{k} ({old.get(k)!r} there, {ident.get(k)!r} here)"
                              for k in differ)
            raise ConfigError(f"{folder} holds the rows of another run: {shown} differ; "
                              "write to another folder")
        return
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ident, indent=1, sort_keys=True))


def reproduce_dry_run(experiment: str, preset_name: str, out: str | Path, *,
                      tasks: Sequence[str] | None = None, overrides: Overrides | None = None,
                      cache: str | None = None,
                      costs: Sequence[str | Path] = ()) -> dict[str, Any]:
    """The cells ``experiment`` would play and their predicted CPU minutes
    (:func:`ltbench.experiments.sweep.costs.dry_run` of each of its sweeps); nothing runs."""
    from ltbench.core.presets import preset
    from ltbench.experiments.sweep.costs import dry_run
    from ltbench.learning.pipeline import cache_root

    if experiment not in BUILDERS:
        from ltbench.core.errors import UnknownNameError

        raise UnknownNameError("experiment", experiment, BUILDERS)
    preset(preset_name)
    folder = Path(out)
    root = Path(cache).resolve() if cache else cache_root().resolve()
    docs: list[dict[str, Any]] = []

    def run(spec: SweepSpec) -> SweepResult:
        docs.append(dry_run(spec, folder, cache=str(root), costs=costs))
        return SweepResult(folder, folder / "results.csv", len(spec.cells()), 0, 0, [], 0.0)

    setup = Setup(experiment, preset_name, None if tasks is None else tuple(tasks),
                  overrides or Overrides(), run, root, dry=True)
    BUILDERS[experiment](setup)
    cells = [c for d in docs for c in d["cells"]]
    return {"cells": cells, "unmeasured": sum(d["unmeasured"] for d in docs),
            "predicted_cpu_minutes": sum(d["predicted_cpu_minutes"] for d in docs),
            "cost_files": sorted({f for d in docs for f in d["cost_files"]}),
            "gaps": list(dict.fromkeys(setup.gaps))}
