"""The next cell of a sweep that finishes before a deadline: for background workers whose session ends.

A session's processes end with it, and a new session may start on a bare machine, so a cell cut off by the end
of a session is lost whole, checkpoint and all (the checkpoints are not committed); a session that finds the disk
of the last one kept resumes its cells from their checkpoints. This picks, among a protocol's cells of some seeds that
are not finished and not running in another live process, one whose estimated minutes fit in the minutes left: a cell
with a checkpoint on this disk first (its progress is lost if the disk is not kept), then one whose shared encoder is
already pretrained on this disk (its siblings' pretraining is otherwise lost too), then the plan's order (seed first,
as the sweep runs them); a cell that would wait for another process's pretraining of its encoder comes last. With
``--fill``, when no cell fits and at least :data:`FILL_MINUTES` are left, it picks one anyway, in the same order, from
a protocol with checkpoints: a worker that would stop idle runs it instead, and its checkpoints keep what it did if
the disk is kept.

A cell's estimate is in wall minutes, times ``margin`` (the workers run at nice 19, slower while other work runs):
its TD3+BC stage, the median ``td3bc_wall_time_s`` of the protocol's finished cells of its variant, plus its
pretraining where the encoder it needs is not on this disk, the median ``pretrain_wall_time_s`` of the protocol's
finished cells (the wall times, not the CPU seconds: a cell that found its shared encoder pretrained records only its
own CPU); a variant without finished cells of this protocol takes the sweep's own estimate (``--dry-run``'s
:func:`~benchmarks.sweep.cost.estimate_cost`: the protocol's measured seconds per step), and a stage without any,
that too. A stage with a checkpoint on this disk counts only its steps left. A dataset not yet on this disk adds
:data:`GENERATE_MINUTES` (the sweep makes it before the cell).

    python -m benchmarks.sweep.fit --protocol authors --seeds 0 --minutes 150 [--exclude DATASET/VARIANT/SEED ...]
        # prints "DATASET VARIANT SEED MINUTES" of the cell to run next, or nothing when none fits
    python -m benchmarks.sweep.fit --protocol authors --seeds 0 --minutes 40 --fill
        # the same, or a cell that does not fit (its MINUTES above the minutes left) when none does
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
from benchmarks.sweep.cells import Cell, is_finished, is_stale, read_claim, run_folder
from benchmarks.sweep.cost import estimate_cost
from benchmarks.sweep.plan import plan
from benchmarks.sweep.protocols import PROTOCOLS, Protocol
from sb3_bisim.data.generate import default_output
from sb3_bisim.errors import ModelFileError
from sb3_bisim.experiment.checkpoints import read_resume_state
from sb3_bisim.experiment.folders import read_json
from sb3_bisim.experiment.pretrain_run import finished_pretrain

#: the default factor on a cell's estimate
MARGIN = 1.15
#: minutes to allow for making a dataset of 1M transitions that is not on this disk yet (hopper-medium-v5 took about
#: 3.5 here, by its progress bar)
GENERATE_MINUTES = 6.0
#: the fewest minutes left in which ``--fill`` starts a cell that does not fit (an authors cell writes a checkpoint
#: every ~3 min of TD3+BC and ~1.2 min of pretraining)
FILL_MINUTES = 15.0


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A cell left: its estimated minutes (with the margin) and its state."""

    cell: Cell
    minutes: float
    encoder_ready: bool
    running: bool
    #: the steps of pretraining and of TD3+BC that its checkpoints on this disk hold (0: none)
    saved: tuple[int, int] = (0, 0)
    #: its encoder is being pretrained by another live process now (the cell would wait for it)
    waits: bool = False

    @property
    def name(self) -> str:
        return f"{self.cell.dataset}/{self.cell.variant}/seed{self.cell.seed}"


def _running(cell: Cell) -> bool:
    """Whether the cell's claim is held (by a live process of this host, or by another host: the sweep's rule)."""
    holder = read_claim(cell)
    return holder is not None and not is_stale(holder)


def _shared_folder(cell: Cell) -> pathlib.Path | None:
    """The run folder of the encoder that ``cell`` shares with its siblings (None: none to share)."""
    pretrain = train_config(cell).pretrain
    if not cell.protocol.share_pretraining or pretrain is None:
        return None
    return shared_pretraining_folder(cell, pretrain)


def _encoder_ready(cell: Cell) -> bool:
    """Whether the encoder that ``cell`` shares with its siblings is pretrained on this disk (False: none to share)."""
    folder = _shared_folder(cell)
    return folder is not None and finished_pretrain(folder) is not None


def _saved_steps(cell: Cell) -> tuple[int, int]:
    """The steps of ``(pretraining, TD3+BC)`` that the checkpoints of ``cell`` on this disk hold: its shared
    encoder's ``checkpoint.pt`` (the steps of its ``diagnostics.json``) and its run folder's ``checkpoint.zip``
    (what cannot be read counts as none: the sweep would start that stage over)."""
    pretrain = train = 0
    folder = _shared_folder(cell)
    if folder is not None and (folder / "checkpoint.pt").is_file():
        saved = read_json(folder / "diagnostics.json")
        steps = saved.get("steps") if isinstance(saved, dict) else None
        pretrain = steps if isinstance(steps, int) and not isinstance(steps, bool) and steps > 0 else 0
    checkpoint = run_folder(cell) / "checkpoint.zip"
    if checkpoint.is_file():
        try:
            train = int(read_resume_state(checkpoint)["num_timesteps"])
        except ModelFileError:
            train = 0
    return pretrain, train


def measured_minutes(protocol: Protocol, out_root: str | pathlib.Path) -> tuple[dict[str, float], float | None]:
    """``({variant: median TD3+BC wall minutes}, median pretraining wall minutes)`` of the protocol's finished
    cells. A cell resumed mid-way counts too: its stage times add up its attempts (each checkpoint keeps the
    stage's seconds so far), so they are whole stages, a little above an uninterrupted one's (the steps after the
    last checkpoint are run twice, counted once)."""
    train: dict[str, list[float]] = {}
    pretrain: list[float] = []
    for path in (pathlib.Path(out_root) / protocol.name).glob("*/*/seed*.json"):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(record, dict) or "final_normalized_score" not in record:
            continue
        if isinstance(record.get("td3bc_wall_time_s"), (int, float)):
            train.setdefault(str(record.get("variant")), []).append(record["td3bc_wall_time_s"] / 60.0)
        if isinstance(record.get("pretrain_wall_time_s"), (int, float)):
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

    def left(done: int, steps: int) -> float:  # the share of a stage of ``steps`` left after ``done``
        return max(0.0, 1.0 - done / steps) if steps > 0 else 1.0

    out = []
    for cell in cells:
        if is_finished(cell.path):
            continue
        ready = _encoder_ready(cell)
        pretrains = train_config(cell).pretrain is not None and not ready
        saved = _saved_steps(cell)
        training = train.get(cell.variant)
        if training is None:
            training = estimate(cell, False)
        minutes = training * left(saved[1], protocol.td3bc_steps)
        if pretrains:
            pretraining = pretrain if cell.variant in train and pretrain is not None else \
                estimate(cell, True) - estimate(cell, False)
            minutes += pretraining * left(saved[0], protocol.pretrain_steps)
        if _dataset_missing(cell):
            minutes += GENERATE_MINUTES
        out.append(Candidate(cell, minutes * margin, ready, _running(cell), saved))
    # a cell whose encoder a running sibling is pretraining would wait for it (the sweep's lock on the folder)
    busy = {_shared_folder(c.cell) for c in out if c.running and not c.encoder_ready} - {None}
    return [dataclasses.replace(c, waits=True) if not c.running and not c.encoder_ready
            and _shared_folder(c.cell) in busy else c for c in out]


def _order(candidate: Candidate) -> tuple[bool, bool, bool]:
    """Checkpointed cells first, then those whose encoder is on disk; those that would wait last (a stable sort
    keeps the plan's order within each group)."""
    return candidate.waits, candidate.saved == (0, 0), not candidate.encoder_ready


def next_cell(protocol: Protocol, seeds: Sequence[int], out_root: str | pathlib.Path, minutes_left: float,
              exclude: Sequence[str] = (), margin: float = MARGIN, fill: bool = False) -> Candidate | None:
    """The cell to run next within ``minutes_left`` (None when none fits): not finished, not running, not in
    ``exclude`` (``dataset/variant/seed<k>`` names); a checkpointed one first, then one whose shared encoder is on
    disk, then the plan's order, and one that would wait for another process's pretraining last. A cell without an
    estimate (no finished cell and no measured seconds per step) never fits.

    :param fill: when none fits, the first such cell that does not fit, if ``minutes_left`` is at least
        :data:`FILL_MINUTES` and the protocol writes checkpoints (what it does is kept where the disk is)
    """
    free = sorted((c for c in candidates(protocol, seeds, out_root, margin) if not c.running
                   and c.name not in exclude), key=_order)
    fits = [c for c in free if c.minutes == c.minutes and c.minutes <= minutes_left]
    if fits:
        return fits[0]
    if fill and free and minutes_left >= FILL_MINUTES and protocol.checkpoint_every:
        return free[0]
    return None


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
    parser.add_argument("--fill", action="store_true", help="when no cell fits, one that does not (at least "
                        f"{FILL_MINUTES:.0f} min left, a protocol with checkpoints): its checkpoints keep its progress "
                        "where the disk outlives the session")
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
            state = "running" if c.running else "waits for its encoder" if c.waits else ""
            if not c.running and c.saved != (0, 0):
                state = f"checkpoint at pretraining step {c.saved[0]}, TD3+BC step {c.saved[1]}"
            elif not c.running and c.encoder_ready:
                state = "encoder on disk"
            print(f"{c.name:<55} {c.minutes:6.1f} min  {state}")
        return 0
    if args.minutes is None:
        parser.error("--minutes is required (or --list)")
    chosen = next_cell(protocol, seeds, args.out, args.minutes, args.exclude, args.margin, args.fill)
    if chosen is not None:
        print(f"{chosen.cell.dataset} {chosen.cell.variant} {chosen.cell.seed} {chosen.minutes:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
