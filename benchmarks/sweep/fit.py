"""The next cell of a sweep that finishes before a deadline: for background workers whose session ends.

A session's processes end with it, and a new session may start on a bare machine, so a cell cut off by the end
of a session is lost whole, checkpoint and all (the checkpoints are not committed). This picks, among a protocol's
cells of some seeds that are not finished and not running in another live process, one whose estimated minutes fit
in the minutes left: a cell whose shared encoder is already pretrained on this disk first (its siblings' pretraining
is otherwise lost with the session), then the plan's order (seed first, as the sweep runs them).

A cell's estimate is in wall minutes, times ``margin`` (the workers run at nice 19, slower while other work runs):
its TD3+BC stage, the median ``td3bc_wall_time_s`` of the protocol's finished cells of its variant, plus its
pretraining where the encoder it needs is not on this disk, the median ``pretrain_wall_time_s`` of the protocol's
finished cells (the wall times, not the CPU seconds: a cell that found its shared encoder pretrained records only its
own CPU); a variant without finished cells of this protocol takes the sweep's own estimate (``--dry-run``'s
:func:`~benchmarks.sweep.cost.estimate_cost`: the protocol's measured seconds per step), and a stage without any,
that too. A dataset not yet on this disk adds :data:`GENERATE_MINUTES` (the sweep makes it before the cell).

    python -m benchmarks.sweep.fit --protocol authors --seeds 0 --minutes 150 [--exclude DATASET/VARIANT/SEED ...]
        # prints "DATASET VARIANT SEED MINUTES" of the cell to run next, or nothing when none fits
    python -m benchmarks.sweep.fit --protocol authors --list   # every cell left, its estimate and its state
    python -m benchmarks.sweep.fit --protocol authors --summary   # the cells left per variant and their estimates
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import statistics
import sys
from collections.abc import Sequence

from benchmarks.paths import SWEEP_RESULTS
from benchmarks.sweep.backends import shared_pretraining_folder, train_config
from benchmarks.sweep.cells import Cell, is_finished, is_stale, read_claim
from benchmarks.sweep.cost import estimate_cost
from benchmarks.sweep.plan import plan
from benchmarks.sweep.protocols import PROTOCOLS, Protocol
from sb3_bisim.data.generate import default_output
from sb3_bisim.experiment.pretrain_run import finished_pretrain

#: the default factor on a cell's estimate
MARGIN = 1.15
#: minutes to allow for making a dataset of 1M transitions that is not on this disk yet (hopper-medium-v5 took about
#: 3.5 here, by its progress bar)
GENERATE_MINUTES = 6.0


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A cell left: its estimated minutes (with the margin) and its state."""

    cell: Cell
    minutes: float
    encoder_ready: bool
    running: bool

    @property
    def name(self) -> str:
        return f"{self.cell.dataset}/{self.cell.variant}/seed{self.cell.seed}"


def _running(cell: Cell) -> bool:
    """Whether the cell's claim is held (by a live process of this host, or by another host: the sweep's rule)."""
    holder = read_claim(cell)
    return holder is not None and not is_stale(holder)


def _encoder_ready(cell: Cell) -> bool:
    """Whether the encoder that ``cell`` shares with its siblings is pretrained on this disk (False: none to share)."""
    pretrain = train_config(cell).pretrain
    if not cell.protocol.share_pretraining or pretrain is None:
        return False
    return finished_pretrain(shared_pretraining_folder(cell, pretrain)) is not None


def measured_minutes(protocol: Protocol, out_root: str | pathlib.Path) -> tuple[dict[str, float], float | None]:
    """``({variant: median TD3+BC wall minutes}, median pretraining wall minutes)`` of the protocol's finished
    cells (those resumed mid-way, whose stage times count only an attempt, left out)."""
    train: dict[str, list[float]] = {}
    pretrain: list[float] = []
    for path in (pathlib.Path(out_root) / protocol.name).glob("*/*/seed*.json"):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(record, dict) or "final_normalized_score" not in record or record.get("resumed_at"):
            continue
        if isinstance(record.get("td3bc_wall_time_s"), (int, float)):
            train.setdefault(str(record.get("variant")), []).append(record["td3bc_wall_time_s"] / 60.0)
        if isinstance(record.get("pretrain_wall_time_s"), (int, float)) and not record.get("pretrain_resumed_at"):
            pretrain.append(record["pretrain_wall_time_s"] / 60.0)
    return {v: statistics.median(m) for v, m in train.items()}, statistics.median(pretrain) if pretrain else None


def _dataset_missing(cell: Cell) -> bool:
    try:
        return not default_output(cell.dataset, cell.dataset_size, 0).exists()
    except Exception:  # not a generated id (a file): nothing to make
        return False


def candidates(protocol: Protocol, seeds: Sequence[int], out_root: str | pathlib.Path,
               margin: float = MARGIN) -> list[Candidate]:
    """The cells of ``seeds`` not finished yet, in the plan's order, each with its estimate."""
    cells = plan(protocol, protocol.datasets, None, seeds, {d: d for d in protocol.datasets}, out_root)
    train, pretrain = measured_minutes(protocol, out_root)
    no_pretraining = dataclasses.replace(protocol, pretrain_steps=0)
    prior: dict[tuple[str, bool], float] = {}  # the sweep's estimate, by variant and with or without pretraining

    def estimate(cell: Cell, with_pretraining: bool) -> float:
        if (cell.variant, with_pretraining) not in prior:
            costed = cell if with_pretraining else dataclasses.replace(cell, protocol=no_pretraining)
            prior[cell.variant, with_pretraining] = estimate_cost([costed], out_root)[0] * 60.0
        return prior[cell.variant, with_pretraining]

    out = []
    for cell in cells:
        if is_finished(cell.path):
            continue
        ready = _encoder_ready(cell)
        pretrains = train_config(cell).pretrain is not None and not ready
        minutes = train.get(cell.variant)
        if minutes is None:
            minutes = estimate(cell, pretrains)
        elif pretrains:
            minutes += pretrain if pretrain is not None else estimate(cell, True) - estimate(cell, False)
        if _dataset_missing(cell):
            minutes += GENERATE_MINUTES
        out.append(Candidate(cell, minutes * margin, ready, _running(cell)))
    return out


def next_cell(protocol: Protocol, seeds: Sequence[int], out_root: str | pathlib.Path, minutes_left: float,
              exclude: Sequence[str] = (), margin: float = MARGIN) -> Candidate | None:
    """The cell to run next within ``minutes_left`` (None when none fits): not finished, not running, not in
    ``exclude`` (``dataset/variant/seed<k>`` names); one whose shared encoder is on disk first, then the plan's order.
    A cell without an estimate (no finished cell and no measured seconds per step) never fits."""
    free = [c for c in candidates(protocol, seeds, out_root, margin) if not c.running and c.name not in exclude
            and c.minutes == c.minutes and c.minutes <= minutes_left]
    free.sort(key=lambda c: not c.encoder_ready)  # stable: the plan's order within each group
    return free[0] if free else None


def _ints(text: str) -> list[int]:
    return [int(s) for s in text.split(",") if s.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", required=True, choices=sorted(PROTOCOLS))
    parser.add_argument("--seeds", type=_ints, default=None, help="comma-separated (the protocol's)")
    parser.add_argument("--out", type=pathlib.Path, default=SWEEP_RESULTS, help="the sweep's results root")
    parser.add_argument("--minutes", type=float, default=None, help="minutes left before the deadline")
    parser.add_argument("--exclude", nargs="*", default=[], help="cells not to pick (DATASET/VARIANT/seedK)")
    parser.add_argument("--margin", type=float, default=MARGIN, help=f"factor on each estimate ({MARGIN})")
    parser.add_argument("--list", action="store_true", help="list every cell left with its estimate")
    parser.add_argument("--summary", action="store_true", help="the cells left per variant, with their estimates")
    args = parser.parse_args(argv)
    protocol = PROTOCOLS[args.protocol]
    seeds = args.seeds if args.seeds is not None else list(protocol.seeds)
    if args.summary:
        by: dict[str, list[float]] = {}
        for c in candidates(protocol, seeds, args.out, args.margin):
            by.setdefault(c.cell.variant, []).append(c.minutes)
        for variant, minutes in by.items():
            print(f"{variant}: {len(minutes)} cells left, {min(minutes):.0f} to {max(minutes):.0f} min each")
        if not by:
            print("no cells left")
        return 0
    if args.list:
        for c in candidates(protocol, seeds, args.out, args.margin):
            state = "running" if c.running else "encoder on disk" if c.encoder_ready else ""
            print(f"{c.name:<55} {c.minutes:6.1f} min  {state}")
        return 0
    if args.minutes is None:
        parser.error("--minutes is required (or --list)")
    chosen = next_cell(protocol, seeds, args.out, args.minutes, args.exclude, args.margin)
    if chosen is not None:
        print(f"{chosen.cell.dataset} {chosen.cell.variant} {chosen.cell.seed} {chosen.minutes:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
