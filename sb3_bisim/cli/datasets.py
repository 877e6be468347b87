"""``sb3-bisim datasets list | make | info``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from sb3_bisim.checks import printable
from sb3_bisim.cli.common import Parser, UsageError, positive_int, seed
from sb3_bisim.data import load_dataset
from sb3_bisim.data.generate import make_dataset
from sb3_bisim.data.registry import DATASETS, PIXEL_DATASETS, RECIPES, available, cached_path


def _cmd_list(args: argparse.Namespace) -> int:
    print(f"{'id':36s} {'env':15s} {'level':14s} {'recipe':8s} {'policy':9s} cached")
    for dataset_id, spec in DATASETS.items():
        cached = cached_path(dataset_id)
        recipe = spec.recipe if spec.policy_files and spec.level != "medium-replay" else "-"
        print(f"{dataset_id:36s} {spec.env_id:15s} {spec.level:14s} {recipe:8s} "
              f"{'yes' if available(dataset_id) else 'missing':9s} {cached if cached.exists() else '-'}")
    print(f"\nrecipes: {'; '.join(f'{name}: {text}' for name, text in RECIPES.items())}")
    print(f"\n{'pixel id':36s} {'renders':28s} {'size':5s} cached")
    for dataset_id, spec in PIXEL_DATASETS.items():
        cached = cached_path(dataset_id)
        print(f"{dataset_id:36s} {spec.state_id:28s} {spec.size:<5d} {cached if cached.exists() else '-'}")
    return 0


def _cmd_make(args: argparse.Namespace) -> int:
    path = make_dataset(args.id, size=args.size, seed=args.seed, out=args.out, format=args.format, force=args.force,
                        progress_bar=not args.no_progress)
    print(path)
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    path = Path(args.path)
    if not path.exists() and not path.is_symlink():
        raise UsageError(f"{path}: no such file or folder")
    dataset = load_dataset(path)
    summary = dataset.summary()
    score = summary["normalized_score"]
    print(f"source:           {printable(str(dataset.source))}")
    print(f"env:              {dataset.env_id}")
    print(f"recipe:           {printable(str(dataset.metadata.get('recipe', '-')))[:40]}")
    print(f"transitions:      {summary['transitions']}")
    print(f"episodes:         {summary['episodes']} ({summary['terminals']} terminal)")
    print(f"mean return:      {summary['mean_return']:.2f} +- {summary['std_return']:.2f}")
    print(f"normalised score: {'-' if score is None else f'{score:.1f}'}")
    print(f"obs / act dims:   {dataset.observations.shape[1]} / {dataset.actions.shape[1]}")
    if dataset.infos:
        print(f"infos:            {printable(', '.join(sorted(dataset.infos)))}")
    print("metadata:         " + json.dumps(dataset.metadata, indent=2, default=str).replace("\n", "\n                  "))
    return 0


def add(sub: Any) -> None:
    """Register ``datasets`` and its subcommands on the ``sb3-bisim`` subparsers ``sub``."""
    p = sub.add_parser("datasets", help="list, generate and inspect offline datasets")
    dsub = p.add_subparsers(dest="datasets_command", required=True, parser_class=Parser)
    p_list = dsub.add_parser("list", help="the generated dataset ids and whether they can be made now")
    p_list.set_defaults(func=_cmd_list)
    p_make = dsub.add_parser("make", help="generate a dataset (default: into the cache $SB3_BISIM_DATA)")
    p_make.add_argument("id", help="dataset id, e.g. hopper-medium-v5")
    p_make.add_argument("--size", type=positive_int, default=None,
                        help="number of transitions (default 1M; medium-expert 2M)")
    p_make.add_argument("--seed", type=seed, default=0)
    p_make.add_argument("--out", type=Path, default=None, help="output file (.hdf5) or folder")
    p_make.add_argument("--format", choices=("d4rl", "minari"), default="d4rl")
    p_make.add_argument("--force", action="store_true", help="replace an existing output")
    p_make.add_argument("--no-progress", action="store_true", help="no progress bar")
    p_make.set_defaults(func=_cmd_make)
    p_info = dsub.add_parser("info", help="summarise a dataset file or folder")
    p_info.add_argument("path")
    p_info.set_defaults(func=_cmd_info)
