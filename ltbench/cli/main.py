"""The ``ltbench`` command line.

Conventions (DESIGN 3.5): every command takes ``--task`` (with or without the
``ltbench/`` prefix), ``--mode``, ``--obs-mode`` and ``--seed`` where they
apply, and ``--json`` where it prints results: commands that produce
episodes print JSON lines, one object per episode and nothing else on
stdout; commands that produce one result print one JSON document. A wrong
argument prints one line on stderr and exits with code 2. Other packages add
subcommands through the ``ltbench.commands`` entry-point group: each entry
is a function ``register(subparsers)`` that adds a parser whose
``func(args) -> int`` runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ltbench.cli.arguments import ArgumentParser, nonnegative_int, positive_int
from ltbench.cli.data import register_collect, register_merge, register_upgrade
from ltbench.cli.probe import register_probe
from ltbench.cli.probe_plot import register_probe_plot
from ltbench.cli.report import register_report, register_tables
from ltbench.cli.reproduce import register_reproduce
from ltbench.cli.sweep import register_sweep
from ltbench.core.errors import LtbenchError
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.core.types import COMMITS, OBS_MODES
from ltbench.experiments.demo import DEMO_EPISODES, DEMO_STEPS
from ltbench.learning.loader import MODES


def _emit(args: argparse.Namespace, doc: Any, human: str) -> None:
    print(json.dumps(doc) if args.json else human)


def _progress(total: int, desc: str, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=not enabled, leave=False)


# --------------------------------------------------------------------- list
def cmd_list(args: argparse.Namespace) -> int:
    from ltbench.core.presets import PRESETS
    from ltbench.core.registry import policy_entry_points, task_specs

    tasks: list[dict[str, Any]] = [
        {"id": s.id, "modes": list(s.modes), "hooks": list(s.hooks), "configs": s.n_configs,
         "splits": s.split_sizes, "episode_seconds": s.episode_seconds,
         "description": s.description}
        for s in task_specs().values()
    ]
    doc: dict[str, Any] = {"tasks": tasks, "policies": sorted(policy_entry_points()),
           "presets": {k: p.note for k, p in PRESETS.items()}}
    lines = ["tasks:"]
    for t in tasks:
        lines.append(f"  {t['id']:<22} modes={','.join(t['modes'])} hooks={','.join(t['hooks'])}"
                     f" configs={t['configs']} splits={t['splits']}")
    lines.append("policies: " + ", ".join(doc["policies"]))
    lines.append("presets:")
    lines += [f"  {k:<6} {note}" for k, note in doc["presets"].items()]
    _emit(args, doc, "\n".join(lines))
    return 0


# ------------------------------------------------------------ rollout, verify
def _run_and_report(args: argparse.Namespace, policy: str, episodes: int,
                    policy_kwargs: dict[str, Any] | None = None,
                    context_length: int = 1, preset: str | None = None,
                    train_steps: int | None = None) -> list[Any]:
    from ltbench.core.errors import ConfigError
    from ltbench.core.registry import task_id
    from ltbench.core.results import append_rows
    from ltbench.evaluation.rollout import episode_json, episode_row, run_episodes
    from ltbench.evaluation.vector import run_episodes_vector, run_prefix_episodes

    task = task_id(args.task)
    configs = _chosen_configs(args, task, episodes)
    if configs is not None:
        episodes = len(configs)
    results = []
    common: dict[str, Any] = dict(
        mode=args.mode, obs_mode=args.obs_mode, perturb=args.perturb,
        env_kwargs={"control_hz": args.control_hz} if args.control_hz else None,
        policy_kwargs=policy_kwargs,
    )
    draw: dict[str, Any] = dict(seed=args.seed, episodes=episodes, configs=configs,
                                split=args.split if configs is None else None)
    video = getattr(args, "video", None)
    num_envs = getattr(args, "num_envs", 1)
    if getattr(args, "prefix_horizon", None) and getattr(args, "expert_prefix", None) is None:
        raise ConfigError("--prefix-horizon needs --expert-prefix")
    if getattr(args, "expert_prefix", None) is not None:
        plan = _prefix_plan(args, task, episodes, configs)
        episodes = len(plan)
        runs = run_prefix_episodes(task, policy, plan, num_envs=num_envs,
                                   horizon=args.prefix_horizon or "stage", **common)
    elif num_envs > 1 and video is None:
        runs = run_episodes_vector(task, policy, num_envs=num_envs, **common, **draw)
    else:
        runs = run_episodes(task, policy, video=video, **common, **draw)
    bar = _progress(episodes, f"{policy} on {task}", enabled=not args.json and episodes > 1)
    for r in runs:
        results.append(r)
        if args.json:
            print(json.dumps(episode_json(r)), flush=True)
        else:
            bar.write(
                f"seed {r.seed:>5}  score {r.score:.3f}  success {int(r.success)}  "
                f"steps {r.steps:>5}  stages {'>'.join(r.stages) or '-'}"
                + (f"  recovered {r.recovered}" if r.fired else "")
                + (f"  took over at {r.extra['takeover_stage']} (step "
                   f"{r.extra['takeover_step']}): {r.extra['takeover_outcome']}"
                   if "prefix" in r.extra else "")
            )
        if getattr(args, "csv", None):
            append_rows(args.csv, [episode_row(r, args.perturb, context_length=context_length,
                                               preset=preset, train_steps=train_steps)])
        bar.update(1)
    bar.close()
    if video is not None:
        print(f"video: {', '.join(map(str, _videos(Path(video), len(results))))}",
              file=sys.stderr)
    return results


def _videos(video: Path, episodes: int) -> list[Path]:
    """Where ``--video`` put each episode's file
    (:func:`ltbench.evaluation.rollout._video_paths`)."""
    if video.suffix.lower() != ".mp4":
        return sorted(video.glob("*.mp4"), key=lambda f: int(f.stem.rsplit("-", 1)[-1]))
    if episodes == 1:
        return [video]
    return [video.with_name(f"{video.stem}-{i}.mp4") for i in range(episodes)]


def _prefix_plan(args: argparse.Namespace, task: str, episodes: int,
                 configs: list[int] | None) -> list[Any]:
    """The takeovers of ``--expert-prefix``: the probe's closed-loop trials over
    the expert's episodes of the evaluation seeds (``ltbench.evaluation.takeover.prefix_plan``)."""
    from ltbench.core.registry import task_spec
    from ltbench.evaluation.takeover import prefix_plan

    hz = float(args.control_hz or task_spec(task).default_control_hz)
    return prefix_plan(task, range(args.seed, args.seed + episodes), control_hz=hz,
                       mode=args.mode, which=args.expert_prefix, configs=configs,
                       split=args.split or "test", workers=getattr(args, "workers", 1))


def _config_ids(task: str, split: str | None) -> tuple[int, ...]:
    """A task's configuration ids (of ``split``), from its env class's
    ``config_ids`` (a single-configuration task has only 0)."""
    from ltbench.core.registry import load_attr, task_spec

    env_cls = load_attr(task_spec(task).entry_point)
    if hasattr(env_cls, "config_ids"):
        return tuple(env_cls.config_ids(split))
    return (0,)


def _chosen_configs(args: argparse.Namespace, task: str, episodes: int) -> list[int] | None:
    """One configuration per episode from ``--config`` / ``--all-configs``, or
    ``None`` (the env draws them, from ``--split`` when given)."""
    from ltbench.core.errors import ConfigError
    from ltbench.core.registry import task_spec

    n = task_spec(task).n_configs
    if args.config is not None:
        if args.all_configs or args.split:
            raise ConfigError("--config cannot be combined with --split or --all-configs")
        if not 0 <= args.config < n:
            raise ConfigError(f"--config must be in [0, {n - 1}] for {task}, got {args.config}")
        return [args.config] * episodes
    if args.all_configs:
        return list(_config_ids(task, args.split))
    return None


def _summary(results: Sequence[Any], label: str) -> str:
    from ltbench.core.stats import bootstrap_interval

    n = len(results)
    if n == 0:
        return f"{label}: no episodes"
    ok = sum(r.success for r in results)
    score = bootstrap_interval([r.score for r in results])
    text = f"{label}: {ok}/{n} succeeded, mean score {score.format(3)} (95% bootstrap CI)"
    prefix = [r for r in results if "prefix" in r.extra]
    if prefix:
        stages: dict[str, list[bool]] = {}
        for r in prefix:
            stages.setdefault(r.extra["takeover_stage"], []).append(
                bool(r.extra["takeover_completed"]))
        text += ("; expert prefix: the policy completed the stage it took over in "
                 f"{sum(sum(v) for v in stages.values())}/{len(prefix)} ("
                 + ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in stages.items()) + ")")
    fired = [r for r in results if r.fired]
    if fired:
        rec = sum(all(r.recovered) for r in fired)
        text += f"; perturbation fired in {len(fired)}/{n}, recovered in {rec}/{len(fired)}"
    return text


def cmd_rollout(args: argparse.Namespace) -> int:
    kwargs = {"checkpoint": args.checkpoint} if args.checkpoint is not None else None
    results = _run_and_report(args, args.policy, args.episodes, kwargs)
    print(_summary(results, f"{args.policy} on {args.task}"),
          file=sys.stderr if args.json else sys.stdout)
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    results = _run_and_report(args, "expert", args.seeds, {"noise": args.noise})
    print(_summary(results, f"expert on {args.task}"),
          file=sys.stderr if args.json else sys.stdout)
    return 0


# --------------------------------------------------------- audit, probe-stage
def cmd_audit(args: argparse.Namespace) -> int:
    from ltbench.core.registry import task_id
    from ltbench.evaluation import aliasing

    task = task_id(args.task)
    seeds = range(args.seed, args.seed + args.seeds)
    configs: list[int | None] = [args.config]
    if args.config is None and (args.mode == "one_shot" or args.all_configs or args.split):
        # the same layout seeds under several configurations, so the audit
        # pairs episodes that share a layout but differ in their target
        ids = _config_ids(task, args.split)
        configs = list(ids if args.all_configs else ids[:: max(1, len(ids) // 4)][:4])
    trajectories = [
        t for config in configs for t in aliasing.collect_expert_trajectories(
            task, seeds, control_hz=args.control_hz or 30, mode=args.mode, config=config)
    ]
    doc = aliasing.audit(trajectories, with_hidden=args.with_hidden)
    pairs = ", ".join(f"{k}: {v}" for k, v in doc["stage_pairs"].items()) or "none"
    human = (f"{task}: {doc['aliased_decision_points']} aliased decision points over "
             f"{doc['episodes']} expert episodes ({doc['timesteps']} timesteps"
             f"{', with hidden' if args.with_hidden else ''}); by stage pair: {pairs}")
    _emit(args, doc, human)
    return 0


def cmd_probe_stage(args: argparse.Namespace) -> int:
    from ltbench.core.registry import task_id
    from ltbench.evaluation import aliasing

    task = task_id(args.task)
    n = args.seeds
    doc = aliasing.probe_stage(
        task, train_seeds=range(args.seed, args.seed + n),
        test_seeds=range(args.seed + 10_000, args.seed + 10_000 + max(2, n // 2)),
        control_hz=args.control_hz or 30,
    )
    lines = [f"{task} stage probe (accuracy between aliased stages at the aliased points):"]
    for p in doc["pairs"]:
        pair = f"  {' vs '.join(p['stages']):<28}"
        if not p["n_test"]:  # no matching observations across the pair: nothing to test
            lines.append(f"{pair} no aliased test points (n=0)")
            continue
        lines.append(
            f"{pair} plain {p['accuracy']:.3f}  with hidden "
            f"{p['accuracy_with_hidden']:.3f}  planted leak {p['accuracy_planted_leak']:.3f}"
            f"  (n={p['n_test']})"
        )
    _emit(args, doc, "\n".join(lines))
    return 0


# ------------------------------------------------------------- demo, soak
def cmd_demo(args: argparse.Namespace) -> int:
    from ltbench.experiments.demo import run_demo
    from ltbench.reporting.probe_plots import probe_rows, render_probes

    start = time.perf_counter()
    paths = run_demo(Path(args.out), steps=args.steps, episodes=args.episodes,
                     workers=args.workers, cache=args.cache, progress=not args.no_progress,
                     demos=args.demos, probe_episodes=args.probe_episodes)
    report = paths["report"].read_text() if paths["report"].exists() else ""
    print("\n".join(line for line in report.splitlines() if line.startswith("|")))
    probes = probe_rows(Path(args.out))
    if probes:
        print("\n" + render_probes(probes).rstrip())
    print(f"demo finished in {(time.perf_counter() - start) / 60:.1f} min")
    for label, path in paths.items():
        print(f"{label + ':':<12}{path}")
    return 0


def cmd_soak(args: argparse.Namespace) -> int:
    from ltbench.core.registry import task_id, task_specs
    from ltbench.evaluation.soak import soak

    tasks = [task_id(args.task)] if args.task else sorted(task_specs())
    ok = True
    for task in tasks:
        report = soak(task, steps=args.steps, seed=args.seed, obs_mode=args.obs_mode)
        ok &= report["finite"] and not report["warnings"]
        print(json.dumps(report) if args.json else
              f"{task}: {report['steps']} random steps, {report['episodes']} episodes, finite="
              f"{report['finite']}, mujoco warnings={report['warnings'] or 'none'}, "
              f"{report['steps_per_second']:.0f} steps/s")
    return 0 if ok else 1


def cmd_train(args: argparse.Namespace) -> int:
    """Under ``torchrun`` every rank trains (data parallel) and rank 0 reports."""
    from ltbench.learning import distributed
    from ltbench.learning.pipeline import train_policy

    out, losses = train_policy(
        args.policy, args.task, context_length=args.context_length, preset_name=args.preset,
        obs_mode=args.obs_mode, data=args.data, init=args.init, seed=args.seed, out=args.out,
        steps=args.steps, workers=args.workers, progress=not args.json,
        model=None if args.registers is None else {"registers": args.registers},
        loader_options={"mode": args.loader_mode, "pair_video": args.pair_video},
    )
    if not distributed.is_main():
        return 0
    head, tail = losses[: max(1, len(losses) // 10)], losses[-max(1, len(losses) // 10):]
    doc: dict[str, Any] = {"checkpoint": str(out), "steps": len(losses),
                           "loss_first": sum(head) / len(head),
                           "loss_last": sum(tail) / len(tail)}
    text = (f"trained {args.policy} for {len(losses)} steps (loss {doc['loss_first']:.4f} -> "
            f"{doc['loss_last']:.4f}); checkpoint: {out}")
    heldout = Path(out) / "heldout.json"
    if heldout.exists():
        doc["heldout"] = json.loads(heldout.read_text())
        h = doc["heldout"]
        text += (f"\nheld-out action-chunk MSE {h['model_mse']:.4f} against "
                 f"{h['mean_action_mse']:.4f} for the mean action (ratio {h['ratio']:.2f}, "
                 f"{h['episodes']} episodes)")
    _emit(args, doc, text)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from ltbench.learning.learned import read_spec

    if Path(args.checkpoint).suffix == ".zip":  # a stable-baselines3 model: the sb3 policy
        args.obs_mode = args.obs_mode or "state"
        results = _run_and_report(args, "sb3", args.episodes, {"checkpoint": args.checkpoint})
        print(_summary(results, f"sb3 ({args.checkpoint}) on {args.task}"),
              file=sys.stderr if args.json else sys.stdout)
        return 0
    spec = read_spec(args.checkpoint)
    args.policy, args.perturb = spec.name, args.perturb
    args.obs_mode = args.obs_mode or spec.obs_mode
    args.control_hz = args.control_hz or spec.control_hz
    kwargs: dict[str, Any] = {"checkpoint": args.checkpoint}
    if args.commit is not None:
        kwargs["commit"] = args.commit
    results = _run_and_report(args, spec.name, args.episodes, kwargs,
                              context_length=spec.context_length, preset=spec.preset or None,
                              train_steps=spec.train_steps)
    print(_summary(results, f"{spec.name} ({args.checkpoint}) on {args.task}"),
          file=sys.stderr if args.json else sys.stdout)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from ltbench import bench
    from ltbench.core.registry import task_id, task_specs

    tasks = [task_id(args.task)] if args.task else sorted(task_specs())
    sections = bench.SECTIONS if args.what == "all" else (args.what,)
    sizes = bench.Sizes(
        steps=args.steps, image_steps=args.image_steps, repeats=args.repeats,
        render_frames=args.render_frames, positions=args.positions,
        latency_repeats=args.latency_repeats, rollout_steps=args.rollout_steps,
        tbptt_contexts=args.tbptt_contexts, full_bptt_contexts=args.full_bptt_contexts,
        segment=args.segment, memory_policies=args.memory_policies,
        train_steps=args.train_steps, sweep_episodes=args.episodes,
        vector_episodes=args.eval_episodes, num_envs=args.num_envs,
        env_threads=args.env_threads, vector_repeats=args.vector_repeats)
    doc = bench.run(sections, sizes, tasks, args.obs_modes.split(","), log=_bench_log)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "bench.json").write_text(json.dumps(doc, indent=1) + "\n")
        (out / "bench.txt").write_text(bench.summary(doc) + "\n")
    _emit(args, doc, bench.summary(doc))
    return 0


# ------------------------------------------------------------------ parser
def _common(p: argparse.ArgumentParser, *, task_required: bool = True, json_: bool = True) -> None:
    p.add_argument("--task", required=task_required, help="task id, e.g. Relay-v0")
    p.add_argument("--mode", default="language", help="language (default) or one_shot")
    p.add_argument("--obs-mode", default="state", help="state, rgb, state+rgb or privileged")
    p.add_argument("--seed", type=int, default=0, help="first seed (episode i uses seed+i)")
    p.add_argument("--control-hz", type=float, default=None, help="control rate (default 30)")
    if json_:
        p.add_argument("--json", action="store_true", help="machine-readable output")


def _bench_log(line: str) -> None:
    print(f"[bench] {line}", file=sys.stderr, flush=True)


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None


def _str_list(text: str) -> tuple[str, ...]:
    return tuple(text.split(","))


def _bench_defaults() -> dict[str, Any]:
    from dataclasses import asdict

    from ltbench.bench import Sizes

    d = asdict(Sizes())
    d["episodes"], d["eval_episodes"] = d["sweep_episodes"], d["vector_episodes"]
    return d


def build_parser() -> ArgumentParser:
    import ltbench

    parser = ArgumentParser(prog="ltbench",
                            description=__doc__.splitlines()[0].replace("``", ""))
    parser.add_argument("--version", action="version", version=f"ltbench {ltbench.__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    p = sub.add_parser("list", help="tasks, policies and presets")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("rollout", help="run a policy on a task")
    _common(p)
    p.set_defaults(seed=EVAL_SEED_START)
    p.add_argument("--policy", required=True)
    p.add_argument("--checkpoint", default=None, metavar="PATH",
                   help="what the policy loads: sb3 a model .zip (ALGO.save), a learned "
                        "policy its checkpoint folder")
    p.add_argument("--episodes", type=positive_int, default=1)
    p.add_argument("--perturb", default=None, metavar="HOOK")
    p.add_argument("--video", default=None, metavar="PATH",
                   help="a folder (one video per episode) or an .mp4 file")
    p.add_argument("--csv", default=None, metavar="PATH", help="append one row per episode")
    p.add_argument("--num-envs", type=positive_int, default=1,
                   help="environments stepped in one batch (not with --video)")
    _config_options(p, "one episode")
    p.set_defaults(func=cmd_rollout)

    p = sub.add_parser("verify", help="the scripted expert's success and recovery")
    _common(p)
    p.add_argument("--seeds", type=positive_int, default=20)
    p.add_argument("--perturb", default=None, metavar="HOOK")
    p.add_argument("--noise", type=float, default=0.0, help="expert action noise")
    p.add_argument("--csv", default=None, metavar="PATH")
    _config_options(p, "one episode")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("audit", help="find the aliased decision points of expert episodes")
    _common(p)
    p.add_argument("--seeds", type=positive_int, default=10)
    p.add_argument("--with-hidden", action="store_true", help="add the hidden state (never stage)")
    _config_options(p, "every seed")
    p.set_defaults(func=cmd_audit)

    p = sub.add_parser("probe-stage", help="can one observation tell the aliased stages apart?")
    _common(p)
    p.add_argument("--seeds", type=positive_int, default=12, help="training seeds")
    p.set_defaults(func=cmd_probe_stage)

    p = sub.add_parser("demo", help="the main job: a tiny context sweep on Relay (GDN at "
                                    "contexts 4, 16, 64 and single-step): results CSV, report, "
                                    "plots")
    p.add_argument("--out", default="demo_out")
    p.add_argument("--steps", type=positive_int, default=DEMO_STEPS,
                   help="training steps per policy")
    p.add_argument("--episodes", type=positive_int, default=DEMO_EPISODES,
                   help="evaluation episodes per cell")
    p.add_argument("--demos", type=positive_int, default=None,
                   help="expert demonstrations (default: the tiny preset's 60)")
    p.add_argument("--probe-episodes", type=positive_int, default=None,
                   help="held-out expert episodes per memory probe (default: the probe's)")
    p.add_argument("--workers", type=positive_int, default=2)
    p.add_argument("--cache", default=None, help="checkpoint and dataset cache (default "
                                                 "$LTBENCH_CACHE)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("soak", help="random-action soak: finite state, no MuJoCo warnings")
    _common(p, task_required=False)
    p.add_argument("--steps", type=positive_int, default=10_000)
    p.set_defaults(func=cmd_soak)

    p = sub.add_parser("train", help="train a learned policy on expert demonstrations")
    p.add_argument("--policy", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--context-length", type=positive_int, default=1)
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"])
    p.add_argument("--obs-mode", default="state")
    p.add_argument("--data", action="append", default=None, metavar="DIR",
                   help="a dataset from ltbench collect (repeat for several, e.g. "
                        "demonstration videos and robot episodes)")
    p.add_argument("--loader-mode", default="full", choices=MODES,
                   help="how DAgger episodes train: full (every step, its own action), "
                        "distillation (robot steps as context, corrections as targets), "
                        "dagger_standard (correction runs only), relabel (every step, the "
                        "expert's action)")
    p.add_argument("--pair-video", action="store_true",
                   help="one-shot training: each sequence is a demonstration video, then a "
                        "robot episode of the same configuration")
    p.add_argument("--init", default=None, metavar="DIR", help="start from a checkpoint")
    p.add_argument("--registers", type=nonnegative_int, default=None, metavar="N",
                   help="register tokens per timestep (default: the preset's for sequence "
                        "policies, none for single_step, history and oracle_stage); on "
                        "single_step, the single-step + registers ablation and the base a "
                        "RoboTTT with the preset's registers starts from (--init)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=positive_int, default=None, help="override the preset's steps")
    p.add_argument("--workers", type=positive_int, default=1, help="collection workers")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a checkpoint on evaluation seeds")
    p.add_argument("--checkpoint", required=True, metavar="DIR",
                   help="a checkpoint folder (ltbench train), or a stable-baselines3 "
                        "model .zip (run as the sb3 policy)")
    p.add_argument("--task", required=True)
    p.add_argument("--episodes", type=positive_int, default=20)
    p.add_argument("--seed", type=int, default=EVAL_SEED_START, help="first evaluation seed")
    p.add_argument("--mode", default="language")
    p.add_argument("--obs-mode", default=None, help="default: the checkpoint's")
    p.add_argument("--control-hz", type=float, default=None, help="default: the checkpoint's")
    p.add_argument("--perturb", default=None, metavar="HOOK")
    p.add_argument("--csv", default=None, metavar="PATH")
    p.add_argument("--num-envs", type=positive_int, default=8,
                   help="environments stepped in one batch (default 8, at most --episodes)")
    p.add_argument("--commit", choices=COMMITS, default=None,
                   help="sequence policies: commit the temporal state from a pass over "
                        "fresh noise (noise, the default), from a pass over the clean "
                        "chunk, or from the last denoising pass")
    p.add_argument("--expert-prefix", nargs="?", const="all", default=None, metavar="WHICH",
                   help="expert-prefix episodes: the scripted expert drives each evaluation "
                        "seed to the start of a stage holding an aliased decision (the "
                        "audit's, in the expert's own episode of that seed), the policy "
                        "observes it and takes over there. WHICH: all (the default: one "
                        "episode per seed and decision stage), first, last, or a stage name "
                        "(that stage on every seed)")
    p.add_argument("--prefix-horizon", choices=["stage", "episode"], default=None,
                   help="with --expert-prefix: the episode ends with the stage the policy "
                        "took over in (stage, the default; at most twice the expert's steps "
                        "in it, at least 5 s) or runs to its own end (episode)")
    p.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                   help="with --expert-prefix: processes recording the expert's episodes "
                        "the takeovers are planned on (default: up to 2)")
    p.add_argument("--json", action="store_true")
    _config_options(p, "one episode")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("bench", help="performance figures, each a ratio measured in one run")
    p.add_argument("what", nargs="?", default="env", choices=["env", "policy", "train", "sweep",
                                                              "all"])
    p.add_argument("--task", default=None, help="env: one task (default: every registered one)")
    p.add_argument("--obs-modes", default=",".join(OBS_MODES), help="env: comma-separated")
    p.add_argument("--out", default=None, metavar="DIR", help="also write bench.json, bench.txt")
    p.add_argument("--json", action="store_true")
    sizes = p.add_argument_group("sizes (the defaults are the reported run; smaller ones "
                                 "for a quick look)")
    d = _bench_defaults()
    for flag, cast, help_ in (
            ("--steps", positive_int, "env: control steps per repeat"),
            ("--image-steps", positive_int, "env: control steps per repeat with images"),
            ("--repeats", positive_int, "repeats of each paired measurement (median)"),
            ("--render-frames", positive_int, "env: frames per camera and size"),
            ("--positions", _int_list, "policy: context positions, comma-separated"),
            ("--latency-repeats", positive_int, "policy: timed steps per position and round"),
            ("--rollout-steps", positive_int, "policy: closed-loop steps"),
            ("--tbptt-contexts", _int_list, "train: two contexts with a fixed TBPTT segment"),
            ("--full-bptt-contexts", _int_list, "train: two contexts with full BPTT"),
            ("--segment", positive_int, "train: the TBPTT segment"),
            ("--memory-policies", _str_list, "train: policies whose peak memory is measured"),
            ("--train-steps", positive_int, "train: timed steps per policy"),
            ("--episodes", positive_int, "sweep: episodes per local-pool run"),
            ("--eval-episodes", positive_int, "sweep: episodes per evaluation mode"),
            ("--num-envs", positive_int, "sweep: environments of the vector env"),
            ("--env-threads", positive_int, "sweep: threads stepping them (threaded run)"),
            ("--vector-repeats", positive_int, "sweep: interleaved repeats of the evaluations")):
        dest = flag[2:].replace("-", "_")
        value = d[dest]
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        sizes.add_argument(flag, type=cast, default=value,
                           help=f"{help_} ({'each helper its own' if value is None else shown})")
    p.set_defaults(func=cmd_bench)

    register_collect(sub)
    register_merge(sub)
    register_upgrade(sub)
    register_report(sub)
    register_probe(sub)
    register_probe_plot(sub)
    register_sweep(sub)
    register_reproduce(sub)
    register_tables(sub)

    from ltbench.core.registry import command_entry_points, load_attr

    for path in command_entry_points().values():
        load_attr(path)(sub)
    return parser


def _config_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--config", type=int, default=None, help="one configuration id")
    p.add_argument("--split", choices=["train", "test"], default=None,
                   help="draw configurations from a split")
    p.add_argument("--all-configs", action="store_true",
                   help=f"{what} per configuration of --split (all without)")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except LtbenchError as err:
        print(f"ltbench {args.command}: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
