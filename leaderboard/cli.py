"""``ltbench submit``, ``ltbench leaderboard build`` and ``ltbench leaderboard
reference``, added to the ltbench CLI through the ``ltbench.commands``
entry-point group (the core never imports ``leaderboard``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

DEFAULT_BOARD = "leaderboard/entries"


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positions(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"positions must be >= 1, got {text!r}")
    return values


def register(subparsers: Any) -> None:
    from ltbench.cli.arguments import ArgumentParser

    p = subparsers.add_parser(
        "submit", help="validate submissions, evaluate each in a sandbox, write board entries")
    p.add_argument("folders", nargs="+", metavar="DIR", help="submission folders")
    _plan_arguments(p)
    p.set_defaults(func=cmd_submit)

    board = subparsers.add_parser("leaderboard", help="the leaderboard's pages and references")
    sub = board.add_subparsers(dest="leaderboard_command", required=True,
                               parser_class=ArgumentParser)
    b = sub.add_parser("build", help="render Markdown and a static HTML page from the entries")
    b.add_argument("--board", default=DEFAULT_BOARD, help=f"entries folder ({DEFAULT_BOARD})")
    b.add_argument("--out", required=True, metavar="DIR")
    b.set_defaults(func=cmd_build)
    r = sub.add_parser(
        "reference", help="evaluate one of ltbench's own reference policies (the expert, "
                          "random, a privileged learned policy) in-process and write its entry")
    r.add_argument("which", metavar="expert|random|WEIGHTS",
                   help="expert, random, or a weights file written by ltbench.leaderboard.weights")
    r.add_argument("--name", default=None, help="the entry's name (default from the policy)")
    r.add_argument("--control-hz", type=float, default=5.0,
                   help="control rate of expert and random (a weights file's own rate wins)")
    _plan_arguments(r, sandbox=False)
    r.set_defaults(func=cmd_reference)


def _plan_arguments(p: Any, sandbox: bool = True) -> None:
    """The evaluation plan's options, shared by ``submit`` and ``leaderboard reference``."""
    from ltbench.leaderboard.evaluate import EVAL_SEED_START, OFFICIAL_LATENCY_POSITIONS
    from ltbench.leaderboard.sandbox import SandboxLimits

    limits = SandboxLimits()
    p.add_argument("--board", default=DEFAULT_BOARD, help=f"entries folder ({DEFAULT_BOARD})")
    p.add_argument("--split", choices=["test", "train"], default="test",
                   help="configurations to evaluate on; only test-split entries are official")
    p.add_argument("--episodes", type=_positive_int, default=20, help="episodes per task")
    p.add_argument("--tasks", default=None,
                   help="comma-separated task ids (default: every registered task; "
                        "a subset is not official)")
    p.add_argument("--seed", type=int, default=EVAL_SEED_START,
                   help="first evaluation seed (public seeds; see --seed-secret)")
    p.add_argument("--seed-secret", default=None, metavar="FILE",
                   help="the board operator's secret (at least 16 bytes, kept out of the "
                        "repository): seeds are drawn from it and hidden from the policy, and "
                        "only such an evaluation is official")
    p.add_argument("--probe-episodes", type=int, default=20,
                   help="held-out expert episodes for the memory probe (0: none)")
    p.add_argument("--latency-positions", type=_positions,
                   default=OFFICIAL_LATENCY_POSITIONS,
                   help="context positions to time (default 16,1024,8192)")
    p.add_argument("--json", action="store_true", help="one JSON line per entry")
    if not sandbox:
        return
    p.add_argument("--step-timeout", type=float, default=limits.step_s, help="seconds per step")
    p.add_argument("--episode-timeout", type=float, default=limits.episode_s,
                   help="seconds of policy time per episode")
    p.add_argument("--load-timeout", type=float, default=limits.load_s,
                   help="seconds to start the sandbox and build the policy")
    p.add_argument("--memory-mib", type=_positive_int, default=limits.memory_mib,
                   help="address-space limit of the policy process")


def _plan(args: argparse.Namespace) -> Any:
    """The :class:`ltbench.leaderboard.evaluate.EvalPlan` of ``submit``'s or
    ``reference``'s options."""
    from ltbench.core.errors import ConfigError
    from ltbench.leaderboard.evaluate import EvalPlan
    from ltbench.leaderboard.sandbox import SandboxLimits

    base = SandboxLimits()
    secret: bytes | None = None
    hidden: tuple[str, ...] = ()
    if args.seed_secret is not None:
        path = Path(args.seed_secret).resolve()
        if not path.is_file():
            raise ConfigError(f"--seed-secret {args.seed_secret}: no such file")
        secret, hidden = path.read_bytes().strip(), (str(path),)
    limits = base if not hasattr(args, "step_timeout") else SandboxLimits(
        step_s=args.step_timeout, episode_s=args.episode_timeout, load_s=args.load_timeout,
        memory_mib=args.memory_mib, cpu_s=base.cpu_s, file_mib=base.file_mib, hidden=hidden)
    plan = EvalPlan(
        tasks=tuple(args.tasks.split(",")) if args.tasks else None, episodes=args.episodes,
        seed=args.seed, split=args.split, probe_episodes=args.probe_episodes,
        latency_positions=args.latency_positions, seed_secret=secret, limits=limits)
    plan.task_ids()  # unknown task names fail here, before any evaluation
    return plan


def cmd_submit(args: argparse.Namespace) -> int:
    """Each folder in turn; a refused or failing one never stops the others."""
    from ltbench.leaderboard.evaluate import evaluate
    from ltbench.leaderboard.submission import SubmissionError, validate

    plan = _plan(args)
    refused = 0
    for folder in args.folders:
        try:
            submission = validate(folder)
        except SubmissionError as err:
            refused += 1
            print(f"ltbench submit: refused: {err}", file=sys.stderr)
            if args.json:
                print(json.dumps({"folder": folder, "refused": err.problems}))
            continue
        path = evaluate(submission, plan, args.board)
        doc = json.loads((path / "entry.json").read_text())
        if args.json:
            print(json.dumps({"folder": folder, "entry": str(path), "failures": doc["failures"],
                              "mean_score": doc["mean_score"]}))
        else:
            print(f"{submission.name}: entry {path} (mean score {doc['mean_score']:.3f}, "
                  f"{doc['failures']} failed episodes, "
                  f"{'official' if doc['evaluation']['official'] else 'unofficial'})")
    return 2 if refused else 0


def cmd_reference(args: argparse.Namespace) -> int:
    from ltbench.leaderboard.references import evaluate_reference

    path = evaluate_reference(args.which, _plan(args), args.board, name=args.name,
                              control_hz=args.control_hz)
    doc = json.loads((path / "entry.json").read_text())
    if args.json:
        print(json.dumps({"reference": args.which, "entry": str(path),
                          "mean_score": doc["mean_score"]}))
    else:
        print(f"{doc['name']}: entry {path} (mean score {doc['mean_score']:.3f}, reference)")
    return 0


def cmd_build(args: argparse.Namespace) -> int:
    from ltbench.leaderboard.build import build

    pages = build(args.board, args.out)
    for label, path in pages.items():
        print(f"{label}: {path}")
    return 0
