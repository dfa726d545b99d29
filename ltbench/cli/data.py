"""``ltbench collect``, ``ltbench merge`` and ``ltbench upgrade-datasets``:
the command line of :mod:`ltbench.data` (Minari datasets of expert,
demonstration-video and DAgger episodes)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ltbench.cli.arguments import positive_int
from ltbench.core.seeds import COLLECTION_SEED_STOP
from ltbench.data.collect import CollectConfig, collect
from ltbench.data.dagger import InterventionRule
from ltbench.data.datasets import read_metadata, upgrade_entry_points
from ltbench.data.merge import merge_datasets


def register_collect(subparsers: Any) -> None:
    """Add ``ltbench collect``."""
    p = subparsers.add_parser("collect", help="write expert, demonstration-video or DAgger "
                                              "episodes as a Minari dataset")
    p.add_argument("--task", required=True, help="task id, e.g. Relay-v0")
    p.add_argument("--episodes", type=positive_int, required=True)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="Minari datasets root (set MINARI_DATASETS_PATH=DIR to load)")
    p.add_argument("--split", default="train", help="configurations from this split")
    p.add_argument("--noise", type=float, default=0.0,
                   help="expert action noise (with --dagger expert: the driven expert's)")
    p.add_argument("--perturb", default=None, metavar="HOOK")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes")
    p.add_argument("--seed", type=int, default=0, help=f"first seed (episode i uses seed+i; "
                   f"collection seeds lie in [0, {COLLECTION_SEED_STOP}))")
    p.add_argument("--mode", default="language", help="language (default) or one_shot")
    p.add_argument("--obs-mode", default="state", help="state, rgb, state+rgb or privileged")
    p.add_argument("--control-hz", type=float, default=None, help="control rate (default 30)")
    kind = p.add_mutually_exclusive_group()
    kind.add_argument("--human-video", action="store_true",
                      help="demonstration-phase episodes (observations only)")
    kind.add_argument("--dagger", default=None, metavar="POLICY",
                      help="the policy drives; the expert corrects")
    p.add_argument("--checkpoint", default=None, metavar="DIR", help="the DAgger policy's")
    rule = InterventionRule()
    p.add_argument("--deviation", type=float, default=rule.deviation,
                   help="DAgger: RMS action difference that counts as straying")
    p.add_argument("--patience", type=float, default=rule.patience_s, metavar="SECONDS",
                   help="DAgger: straying this long triggers a takeover")
    p.add_argument("--stall", type=float, default=rule.stall_s, metavar="SECONDS",
                   help="DAgger: no stage progress this long triggers a takeover")
    p.add_argument("--takeover", type=float, default=rule.takeover_s, metavar="SECONDS",
                   help="DAgger: how long the expert drives before handing back")
    p.add_argument("--json", action="store_true", help="print the report as one JSON document")
    p.set_defaults(func=cmd_collect)


def register_merge(subparsers: Any) -> None:
    """Add ``ltbench merge`` (pool datasets, e.g. two DAgger collections)."""
    p = subparsers.add_parser("merge", help="pool datasets of one task (e.g. two DAgger pools)")
    p.add_argument("datasets", nargs="+", metavar="DATASET", help="dataset folders")
    p.add_argument("--out", required=True, metavar="DIR", help="Minari datasets root")
    p.add_argument("--name", default="dagger-pool", help="dataset name (default dagger-pool)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_merge)


def register_upgrade(subparsers: Any) -> None:
    """Add ``ltbench upgrade-datasets`` (old env entry points,
    :func:`ltbench.data.datasets.upgrade_entry_points`)."""
    p = subparsers.add_parser(
        "upgrade-datasets", help="make datasets collected before 0.1.1 recover their env again")
    p.add_argument("root", metavar="DIR", help="a Minari datasets root (MINARI_DATASETS_PATH)")
    p.set_defaults(func=cmd_upgrade)


def cmd_upgrade(args: argparse.Namespace) -> int:
    changed = upgrade_entry_points(args.root)
    for folder in changed:
        print(f"upgraded {folder}")
    print(f"{len(changed)} dataset(s) upgraded under {args.root}")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    kind = "video" if args.human_video else "dagger" if args.dagger else "expert"
    config = CollectConfig(
        task=args.task, episodes=args.episodes, out=args.out, kind=kind, split=args.split,
        seed=args.seed, noise=args.noise, perturb=args.perturb, workers=args.workers,
        mode=args.mode, obs_mode=args.obs_mode, control_hz=args.control_hz, policy=args.dagger,
        checkpoint=args.checkpoint,
        rule=InterventionRule(args.deviation, args.patience, args.stall, args.takeover),
    )
    report = collect(config, progress=not args.json,
                     log=lambda msg: print(msg, file=sys.stderr))
    if args.json:
        print(json.dumps(report.as_dict()))
        return 0
    text = (f"{report.dataset_id}: {report.episodes} episodes, {report.steps} steps "
            f"({report.status}); success {report.success_rate:.2f}, mean score "
            f"{report.mean_score:.3f}")
    if report.collected_steps:
        text += f"; {report.steps_per_second:.0f} env steps/s with {report.workers} worker(s)"
    if config.kind == "dagger":
        text += (f"; robot steps {report.robot_fraction:.3f}, corrections "
                 f"{report.correction_fraction:.3f} ({report.interventions} interventions)")
    print(text + f"\n  {report.path}  (MINARI_DATASETS_PATH={config.out})")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    path = merge_datasets(args.datasets, args.out, name=args.name,
                          log=None if args.json else print)
    if args.json:
        meta = read_metadata(path)
        print(json.dumps({"path": str(path), "dataset_id": meta["settings"]["dataset_id"],
                          "steps": meta["steps"], "correction_fraction":
                          meta["correction_fraction"]}))
    return 0
