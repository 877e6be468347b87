"""benchmarks/sweep/fit.py: the next cell that finishes before a deadline (background workers whose session ends)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from benchmarks.sweep import fit
from benchmarks.sweep.backends import shared_pretraining_folder, train_config
from benchmarks.sweep.cells import claim_path, result_path, run_folder
from benchmarks.sweep.cost import estimate_cost
from benchmarks.sweep.plan import plan
from benchmarks.sweep.protocols import PROTOCOLS

AUTHORS = PROTOCOLS["authors"]


def _cells(out, seeds=(0,)):
    return plan(AUTHORS, AUTHORS.datasets, None, seeds, {d: d for d in AUTHORS.datasets}, out)


def _finish(out, dataset, variant, seed, **record):
    path = result_path(out, "authors", dataset, variant, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"final_normalized_score": 50.0, "variant": variant, **record}))


def _pretrained(cell):
    """The shared encoder of ``cell``'s dataset and seed, finished, where the sweep looks for it."""
    folder = shared_pretraining_folder(cell, train_config(cell).pretrain)
    folder.mkdir(parents=True)
    (folder / "encoder.pt").write_bytes(b"x")
    (folder / "diagnostics.json").write_text(json.dumps({"curves": {}}))


@pytest.fixture(autouse=True)
def _datasets_on_disk(monkeypatch):
    """Every dataset counts as made already (the allowance for making one has a test of its own)."""
    monkeypatch.setattr(fit, "_dataset_missing", lambda cell: False)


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
    # the same pid on another host is that host's process: its claim holds, as the sweep's own claims do (and
    # cells[2], which shares the encoder that cells[1] pretrains, would wait for it: it comes last)
    claim.write_text(json.dumps({"host": "elsewhere", "pid": dead.pid, "started": "then"}))
    assert fit.next_cell(AUTHORS, [0], tmp_path, 10_000).cell == cells[3]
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
    assert fit.main(["--protocol", "authors", "--out", str(tmp_path), "--summary"]) == 0
    lines = capsys.readouterr().out.splitlines()
    per_variant = {v: sum(c.variant == v for c in _cells(tmp_path, AUTHORS.seeds)) for v in AUTHORS.variants_of(first.dataset)}
    assert [line.split(":")[0] for line in lines] == list(per_variant)
    assert all(f": {per_variant[line.split(':')[0]]} cells left" in line for line in lines)
    with pytest.raises(SystemExit):
        fit.main(["--protocol", "authors", "--out", str(tmp_path)])


def test_finished_cells_of_the_protocol_give_their_variants_wall_minutes(tmp_path, monkeypatch):
    cells = _cells(tmp_path)
    td3bc = [c for c in cells if c.variant == "td3bc"]
    paper = [c for c in cells if c.variant == "simsr_rs_ebs_paper"]
    # two td3bc cells (50 and 70 min of TD3+BC: median 60) and one encoder cell (80 + 12 min of pretraining)
    _finish(tmp_path, td3bc[0].dataset, "td3bc", 0, td3bc_wall_time_s=50 * 60.0)
    _finish(tmp_path, td3bc[1].dataset, "td3bc", 0, td3bc_wall_time_s=70 * 60.0)
    _finish(tmp_path, paper[0].dataset, "simsr_rs_ebs_paper", 0, td3bc_wall_time_s=80 * 60.0,
            pretrain_wall_time_s=12 * 60.0)
    assert fit.measured_minutes(AUTHORS, tmp_path) == ({"td3bc": 60.0, "simsr_rs_ebs_paper": 80.0}, 12.0)
    # a resumed cell's stage times add up its attempts: it counts as any other (median of 50, 70 and 75: 70)
    _finish(tmp_path, td3bc[2].dataset, "td3bc", 0, td3bc_wall_time_s=75 * 60.0, resumed_at=[100_000])
    assert fit.measured_minutes(AUTHORS, tmp_path)[0]["td3bc"] == 70.0
    (result_path(tmp_path, "authors", td3bc[2].dataset, "td3bc", 0)).unlink()
    left = {c.name: c.minutes for c in fit.candidates(AUTHORS, [0], tmp_path, margin=1.0)}
    assert left[f"{td3bc[3].dataset}/td3bc/seed0"] == pytest.approx(60.0)
    assert left[f"{paper[1].dataset}/simsr_rs_ebs_paper/seed0"] == pytest.approx(92.0)  # with its pretraining
    # a variant with no finished cell of its own takes the sweep's estimate
    norm = next(c for c in cells if c.variant == "simsr_rs_ebs_norm" and c.dataset == paper[1].dataset)
    assert left[f"{norm.dataset}/simsr_rs_ebs_norm/seed0"] == pytest.approx(estimate_cost([norm], tmp_path)[0] * 60)
    # an encoder on disk takes the pretraining off; a dataset not on disk adds the time to make it
    _pretrained(paper[1])
    monkeypatch.setattr(fit, "_dataset_missing", lambda cell: cell.dataset == td3bc[3].dataset)
    left = {c.name: c.minutes for c in fit.candidates(AUTHORS, [0], tmp_path, margin=1.0)}
    assert left[f"{paper[1].dataset}/simsr_rs_ebs_paper/seed0"] == pytest.approx(80.0)
    assert left[f"{td3bc[3].dataset}/td3bc/seed0"] == pytest.approx(60.0 + fit.GENERATE_MINUTES)


def test_a_dataset_counts_as_missing_until_its_file_is_where_the_sweep_makes_it(tmp_path, monkeypatch):
    from sb3_bisim.data.generate import default_output

    monkeypatch.undo()  # the real check, not the autouse stand-in
    monkeypatch.setenv("SB3_BISIM_DATA", str(tmp_path / "data"))
    cell = _cells(tmp_path)[0]
    assert fit._dataset_missing(cell)
    path = default_output(cell.dataset, cell.dataset_size, 0)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"")
    assert not fit._dataset_missing(cell)


def _checkpoint(cell, steps):
    """A TD3+BC checkpoint of ``cell`` at ``steps`` in its run folder (the resume state only: what fit reads)."""
    import zipfile

    from sb3_bisim.experiment.checkpoints import RESUME_MEMBER

    folder = run_folder(cell)
    folder.mkdir(parents=True, exist_ok=True)
    state = {"format": "sb3_bisim.resume", "num_timesteps": steps, "rng": {}, "callbacks": {},
             "logger": {"values": {}, "counts": {}}}
    with zipfile.ZipFile(folder / "checkpoint.zip", "w") as archive:
        archive.writestr(RESUME_MEMBER, json.dumps(state))


def test_a_checkpointed_cell_goes_first_and_counts_only_the_steps_it_has_left(tmp_path):
    cells = _cells(tmp_path)
    td3bc = [c for c in cells if c.variant == "td3bc"]
    paper = [c for c in cells if c.variant == "simsr_rs_ebs_paper"]
    _finish(tmp_path, td3bc[0].dataset, "td3bc", 0, td3bc_wall_time_s=100 * 60.0)
    _finish(tmp_path, paper[0].dataset, "simsr_rs_ebs_paper", 0, td3bc_wall_time_s=100 * 60.0,
            pretrain_wall_time_s=20 * 60.0)
    last = td3bc[-1]  # the plan's last td3bc cell, a quarter of it done
    _checkpoint(last, AUTHORS.td3bc_steps // 4)
    # an encoder cell whose shared pretraining is half done (its checkpoint and the steps of its sidecar)
    folder = shared_pretraining_folder(paper[-1], train_config(paper[-1]).pretrain)
    folder.mkdir(parents=True)
    (folder / "checkpoint.pt").write_bytes(b"x")
    (folder / "diagnostics.json").write_text(json.dumps({"steps": AUTHORS.pretrain_steps // 2, "curves": {}}))
    left = {c.name: c for c in fit.candidates(AUTHORS, [0], tmp_path, margin=1.0)}
    name = f"{last.dataset}/td3bc/seed0"
    assert left[name].saved == (0, AUTHORS.td3bc_steps // 4) and left[name].minutes == pytest.approx(75.0)
    pretraining = f"{paper[-1].dataset}/simsr_rs_ebs_paper/seed0"
    assert left[pretraining].saved == (AUTHORS.pretrain_steps // 2, 0)
    assert left[pretraining].minutes == pytest.approx(100.0 + 10.0)
    assert left[f"{paper[1].dataset}/simsr_rs_ebs_paper/seed0"].minutes == pytest.approx(120.0)  # none saved
    # the checkpointed cells first, in the plan's order
    assert fit.next_cell(AUTHORS, [0], tmp_path, 10_000).cell in (last, paper[-1])
    first = min(cells.index(last), cells.index(paper[-1]))
    assert fit.next_cell(AUTHORS, [0], tmp_path, 10_000).cell == cells[first]
    # a checkpoint that cannot be read counts as none (the sweep would start over)
    (run_folder(last) / "checkpoint.zip").write_bytes(b"not a zip")
    left = {c.name: c for c in fit.candidates(AUTHORS, [0], tmp_path, margin=1.0)}
    assert left[name].saved == (0, 0) and left[name].minutes == pytest.approx(100.0)


def test_a_cell_whose_encoder_a_running_sibling_pretrains_comes_last(tmp_path):
    cells = _cells(tmp_path)
    paper = next(c for c in cells if c.variant == "simsr_rs_ebs_paper")
    norm = next(c for c in cells if c.variant == "simsr_rs_ebs_norm" and c.dataset == paper.dataset)
    claim = claim_path(paper)
    claim.parent.mkdir(parents=True, exist_ok=True)
    claim.write_text(json.dumps({"host": os.uname().nodename, "pid": os.getpid(), "started": "now"}))
    left = {c.name: c for c in fit.candidates(AUTHORS, [0], tmp_path)}
    assert left[f"{norm.dataset}/simsr_rs_ebs_norm/seed0"].waits
    assert sum(c.waits for c in left.values()) == 1  # the td3bc cell beside it needs no encoder
    order = [c.cell for c in sorted((c for c in left.values() if not c.running), key=fit._order)]
    assert order[-1] == norm
    # once the encoder is on disk, nothing waits
    _pretrained(paper)
    assert not any(c.waits for c in fit.candidates(AUTHORS, [0], tmp_path))


def test_fill_picks_a_cell_that_does_not_fit_only_with_time_for_checkpoints(tmp_path, capsys):
    import dataclasses

    cells = _cells(tmp_path)
    _checkpoint(cells[4], 10_000)
    assert fit.next_cell(AUTHORS, [0], tmp_path, 40) is None
    chosen = fit.next_cell(AUTHORS, [0], tmp_path, 40, fill=True)
    assert chosen is not None and chosen.cell == cells[4] and chosen.minutes > 40  # the checkpointed one
    assert fit.next_cell(AUTHORS, [0], tmp_path, fit.FILL_MINUTES - 1, fill=True) is None
    assert fit.next_cell(AUTHORS, [0], tmp_path, 40, exclude=[chosen.name], fill=True).cell == cells[0]
    # a protocol without checkpoints would lose it all: no fill
    assert fit.next_cell(dataclasses.replace(AUTHORS, checkpoint_every=None), [0], tmp_path, 40, fill=True) is None
    assert fit.main(["--protocol", "authors", "--seeds", "0", "--out", str(tmp_path), "--minutes", "40",
                     "--fill"]) == 0
    dataset, variant, seed, minutes = capsys.readouterr().out.split()
    assert (dataset, variant, int(seed)) == (cells[4].dataset, cells[4].variant, 0) and float(minutes) > 40
    assert fit.main(["--protocol", "authors", "--seeds", "0", "--out", str(tmp_path), "--list"]) == 0
    assert "TD3+BC step 10000" in capsys.readouterr().out
