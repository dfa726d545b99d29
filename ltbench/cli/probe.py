"""``ltbench probe``: the memory probe (:mod:`ltbench.evaluation.probe`) from the
command line, its document as text or JSON and its rows into a CSV."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Mapping
from typing import Any

from ltbench.cli.arguments import positive_int
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.evaluation.decisions import DEFAULT_CONFIGS
from ltbench.evaluation.probe import append_probe_rows, run_probe


def register_probe(subparsers: Any) -> None:
    """Add ``ltbench probe``."""
    p = subparsers.add_parser("probe", help="aliased-decision accuracy: teacher-forced "
                                            "memory probe at the audit's decision points")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", default=None, metavar="DIR", help="a trained policy")
    who.add_argument("--policy", default=None,
                     help="a registered policy without a checkpoint (random, expert, ...)")
    p.add_argument("--task", required=True, help="task id, e.g. Relay-v0")
    p.add_argument("--mode", default="language", help="language (default) or one_shot")
    p.add_argument("--obs-mode", default=None,
                   help="default: the checkpoint's, else state (oracle_stage: privileged)")
    p.add_argument("--control-hz", type=float, default=None,
                   help="default: the checkpoint's, else the task's")
    p.add_argument("--episodes", type=positive_int, default=20, help="evaluation seeds")
    p.add_argument("--seed", type=int, default=EVAL_SEED_START, help="first evaluation seed")
    p.add_argument("--configs", type=positive_int, default=DEFAULT_CONFIGS,
                   help="one_shot: held-out configurations per seed")
    p.add_argument("--train-seed", type=int, default=None, help="recorded in the CSV rows")
    p.add_argument("--closed-loop", action="store_true",
                   help="also run the expert-prefix closed-loop trials")
    p.add_argument("--csv", default=None, metavar="PATH",
                   help="append one row per decision (and closed-loop trial)")
    p.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1),
                   help="processes recording the held-out expert episodes (default: up to 2)")
    p.add_argument("--json", action="store_true", help="print one JSON document")
    p.set_defaults(func=cmd_probe)


def _fmt(doc: Mapping[str, Any], key: str = "accuracy") -> str:
    """``0.500 [0.393, 0.607]`` from ``key``, ``key_low`` and ``key_high``."""
    value, low, high = doc.get(key), doc.get(f"{key}_low"), doc.get(f"{key}_high")
    return "-" if value is None else f"{value:.3f} [{low:.3f}, {high:.3f}]"


def human_summary(doc: Mapping[str, Any]) -> str:
    """The probe document as a few lines of text."""
    who = doc["policy"] + (f" ({doc['checkpoint']})" if doc.get("checkpoint") else "")
    lines = [f"probe {who} on {doc['task']} [{doc['mode']}], L={doc['context_length']}: "
             + (f"aliased-decision accuracy {_fmt(doc)} (95% Wilson) over "
                f"{doc['decisions']} decisions in {doc['episodes']} episodes; chance "
                f"{doc['chance']}" if doc["decisions"] else
                f"no aliased decision points in {doc['episodes']} episodes")]
    if doc["decisions"]:
        lines.append("  by distance (timesteps back to the evidence, time-warped):")
        lines += [f"    {b['bin']:>7}  {_fmt(b)}  n={b['decisions']}" for b in doc["by_distance"]]
        lines.append("  by stage: " + ", ".join(f"{k} {v['accuracy']:.3f} (n={v['decisions']})"
                                              for k, v in doc["by_stage"].items()))
    cl = doc.get("closed_loop")
    if cl is not None:
        lines.append(f"  closed loop: right branch {cl['right']}/{cl['trials']} "
                     f"{_fmt(cl, 'rate')}, wrong {cl['wrong']}, timeout {cl['timeout']}")
    lines.append(f"  wall {doc['wall_s']:.1f} s (collect {doc['collect_s']:.1f} s, teacher "
                 f"forcing {doc['teacher_forced_s']:.1f} s)")
    return "\n".join(lines)


def cmd_probe(args: argparse.Namespace) -> int:
    result = run_probe(args.task, policy=args.policy, checkpoint=args.checkpoint,
                       mode=args.mode, obs_mode=args.obs_mode, control_hz=args.control_hz,
                       episodes=args.episodes, seed=args.seed, configs=args.configs,
                       closed=args.closed_loop, train_seed=args.train_seed,
                       workers=args.workers)
    doc = dict(result.document)
    text = human_summary(doc)
    if args.csv:
        doc["csv_rows_written"] = append_probe_rows(args.csv, result.rows())
        text += f"\n  {doc['csv_rows_written']} rows appended to {args.csv}"
    print(json.dumps(doc) if args.json else text)
    return 0
