"""benchmarks/sweep/fit.py: the next cell that finishes before a deadline (background workers whose session ends)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from benchmarks.sweep import fit
from benchmarks.sweep.backends import shared_pretraining_folder, train_config
from benchmarks.sweep.cells import claim_path, result_path
from benchmarks.sweep.cost import estimate_cost
from benchmarks.sweep.plan import plan
from benchmarks.sweep.protocols import PROTOCOLS

AUTHORS = PROTOCOLS["authors"]


def _cells(out, seeds=(0,)):
    return plan(AUTHORS, AUTHORS.datasets, None, seeds, {d: d for d in AUTHORS.datasets}, out)


def _finish(out, dataset, variant, seed):
    path = result_path(out, "authors", dataset, variant, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"final_normalized_score": 50.0}))


def _pretrained(cell):
    """The shared encoder of ``cell``'s dataset and seed, finished, where the sweep looks for it."""
    folder = shared_pretraining_folder(cell, train_config(cell).pretrain)
    folder.mkdir(parents=True)
    (folder / "encoder.pt").write_bytes(b"x")
    (folder / "diagnostics.json").write_text(json.dumps({"curves": {}}))


def test_the_first_cell_of_the_plan_that_fits_and_none_when_none_fits(tmp_path):
    first = _cells(tmp_path)[0]
    minutes = estimate_cost([first], tmp_path)[0] * 60 * fit.MARGIN
    chosen = fit.next_cell(AUTHORS, [0], tmp_path, minutes + 1)
    assert chosen is not None and chosen.cell == first and chosen.minutes == pytest.approx(minutes)
    assert fit.next_cell(AUTHORS, [0], tmp_path, minutes - 1) is None
    # a wider margin needs more time
    assert fit.next_cell(AUTHORS, [0], tmp_path, minutes + 1, margin=fit.MARGIN * 1.1) is None


def test_finished_running_and_excluded_cells_are_skipped(tmp_path):
    cells = _cells(tmp_path)
    _finish(tmp_path, cells[0].dataset, cells[0].variant, 0)
    claim = claim_path(cells[1])
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps({"host": os.uname().nodename, "pid": os.getpid(), "started": "now"}))
    excluded = f"{cells[2].dataset}/{cells[2].variant}/seed0"
    chosen = fit.next_cell(AUTHORS, [0], tmp_path, 10_000, exclude=[excluded])
    assert chosen is not None and chosen.cell == cells[3]
    # a claim of a process that has died does not hold its cell
    dead = subprocess.Popen(["true"])
    dead.wait()
    claim.write_text(json.dumps({"host": os.uname().nodename, "pid": dead.pid, "started": "then"}))
    assert fit.next_cell(AUTHORS, [0], tmp_path, 10_000).cell == cells[1]
    names = [c.name for c in fit.candidates(AUTHORS, [0], tmp_path)]
    assert f"{cells[0].dataset}/{cells[0].variant}/seed0" not in names and len(names) == len(cells) - 1


def test_a_cell_whose_shared_encoder_is_on_disk_goes_first_and_costs_no_pretraining(tmp_path):
    cells = _cells(tmp_path)
    encoder_cells = [c for c in cells if train_config(c).pretrain is not None]
    last = encoder_cells[-1]  # the plan's last encoder cell: it would come last without its encoder on disk
    before = {c.name: c.minutes for c in fit.candidates(AUTHORS, [0], tmp_path)}
    _pretrained(last)
    after = {c.name: c for c in fit.candidates(AUTHORS, [0], tmp_path)}
    name = f"{last.dataset}/{last.variant}/seed0"
    assert after[name].encoder_ready and after[name].minutes < before[name]
    # its sibling of the other encoder variant shares it; the cells of other datasets do not
    assert sum(c.encoder_ready for c in after.values()) == 2
    chosen = fit.next_cell(AUTHORS, [0], tmp_path, 10_000)
    assert chosen.cell.dataset == last.dataset and chosen.encoder_ready


def test_the_command_line_prints_the_cell_or_nothing(tmp_path, capsys):
    assert fit.main(["--protocol", "authors", "--seeds", "0", "--out", str(tmp_path), "--minutes", "100000"]) == 0
    dataset, variant, seed, minutes = capsys.readouterr().out.split()
    first = _cells(tmp_path)[0]
    assert (dataset, variant, int(seed)) == (first.dataset, first.variant, 0) and float(minutes) > 0
    assert fit.main(["--protocol", "authors", "--out", str(tmp_path), "--minutes", "1"]) == 0
    assert capsys.readouterr().out == ""
    assert fit.main(["--protocol", "authors", "--seeds", "1", "--out", str(tmp_path), "--list"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(_cells(tmp_path, (1,)))
    with pytest.raises(SystemExit):
        fit.main(["--protocol", "authors", "--out", str(tmp_path)])
