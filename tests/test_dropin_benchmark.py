"""benchmarks/probes/dropin.py, the measured example of the encoder in SB3's algorithms, at tiny sizes: its cells' records,
the rerun that skips finished cells, the resume of an interrupted offline-to-online cell from its cached TD3BC model,
the frozen and fine-tuned encoders, the offline-to-online hand-over, the dry run and the report."""

from __future__ import annotations

import json
import pathlib
import re

import pytest
import torch as th
from fixed_policy import collect_fixed_policy_dataset

from benchmarks.probes import dropin
from sb3_bisim import TD3BC, BisimEncoder, save_dataset

STEPS, EVAL_EVERY = 60, 20
CELLS = ["sac/scratch/seed0", "sac/frozen/seed0", "sac/finetuned/seed0", "sac/finetuned_untrained/seed0",
         "offline_to_online/td3bc_online/seed0", "offline_to_online/td3_scratch/seed0"]


def _args(folder: pathlib.Path, dataset: pathlib.Path, *more: str) -> list[str]:
    return ["--steps", str(STEPS), "--eval-every", str(EVAL_EVERY), "--eval-episodes", "1", "--pretrain-steps", "10",
            "--offline-steps", "40", "--learning-starts", "20", "--seeds", "0", "--dataset", str(dataset),
            "--out", str(folder / "cells"), "--work", str(folder / "work"), "--quiet", *more]


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory) -> pathlib.Path:
    """A small Hopper-v5 dataset (a fixed linear policy's rollouts) for the pretraining and for TD3BC."""
    path = tmp_path_factory.mktemp("data") / "small.hdf5"
    save_dataset(collect_fixed_policy_dataset("Hopper-v5", n=600, seed=0)[0], path)
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory, dataset_file):
    """The five cells of seed 0 run once, with their trained models."""
    folder = tmp_path_factory.mktemp("dropin")
    args = dropin.parser().parse_args(_args(folder, dataset_file))
    cfg = dropin.config_from_args(args)
    models: dict = {}
    outcomes = dropin.run_all(dropin.plan(seeds=[0]), cfg, models=models)
    return folder, cfg, outcomes, models


def _record(cfg, name: str) -> dict:
    return json.loads((cfg.out / f"{name}.json").read_text())


def test_each_cell_writes_its_record_with_the_curve(run):
    _, cfg, outcomes, _ = run
    assert outcomes == dict.fromkeys(CELLS, "ran")
    for name in CELLS:
        record = _record(cfg, name)
        assert record["finished"] and record["seed"] == 0 and record["wall_s"] > 0
        curve = record["curve"]
        assert curve["steps"] == list(range(0, STEPS + 1, EVAL_EVERY))
        for key in ("return_mean", "return_std", "score_mean", "score_std", "returns"):
            assert len(curve[key]) == STEPS // EVAL_EVERY + 1
        # hopper has reference scores: the normalised score is D4RL's of the mean return
        assert curve["score_mean"][-1] == pytest.approx(100 * (curve["return_mean"][-1] + 20.272305) / (3234.3 + 20.272305))
        assert record["settings"]["steps"] == STEPS and record["settings"]["eval_episodes"] == 1
        assert {"torch", "stable_baselines3", "mujoco", "sb3_bisim"} <= set(record["versions"]) and record["cpu"]
    # the work folder holds the shared encoder, the control's untrained one and the offline model, the cells folder
    # only the records
    assert len(list((cfg.work / "encoders").rglob("*.pt"))) == 2 and len(list((cfg.work / "offline").rglob("*.zip"))) == 1
    assert sorted(p.relative_to(cfg.out).as_posix() for p in cfg.out.rglob("*") if p.is_file()) == sorted(
        f"{n}.json" for n in CELLS)


def test_a_rerun_skips_the_finished_cells(run, dataset_file, capsys):
    folder, cfg, _, _ = run
    mtimes = {n: (cfg.out / f"{n}.json").stat().st_mtime_ns for n in CELLS}
    assert dropin.main(_args(folder, dataset_file)) == 0
    assert f"{len(CELLS)} done" in capsys.readouterr().out
    assert {n: (cfg.out / f"{n}.json").stat().st_mtime_ns for n in CELLS} == mtimes
    # other settings: the finished cells are kept, not redone, and the dry run says so
    other = dropin.config_from_args(dropin.parser().parse_args(_args(folder, dataset_file, "--eval-episodes", "2")))
    assert {dropin.cell_status(c, other) for c in dropin.plan(seeds=[0])} == {"other"}
    assert dropin.run_all(dropin.plan(seeds=[0]), other) == dict.fromkeys(CELLS, "other")
    assert {n: (cfg.out / f"{n}.json").stat().st_mtime_ns for n in CELLS} == mtimes


def test_the_frozen_encoder_keeps_the_files_weights_and_the_fine_tuned_one_learns(run):
    _, cfg, _, models = run
    path = pathlib.Path(_record(cfg, "sac/frozen/seed0")["encoder"]["path"])
    assert path.is_relative_to(cfg.work)
    assert _record(cfg, "sac/finetuned/seed0")["encoder"]["path"] == str(path)  # one encoder for both variants
    reference = BisimEncoder.load(path).state_dict()
    nets = ("actor", "critic", "critic_target")
    frozen = [getattr(models["sac/frozen/seed0"], n).features_extractor for n in nets]
    assert all(e.frozen and all(th.equal(e.state_dict()[k], v) for k, v in reference.items()) for e in frozen)
    tuned = [getattr(models["sac/finetuned/seed0"], n).features_extractor for n in nets]
    assert all(not e.frozen for e in tuned)
    assert all(any(not th.equal(e.state_dict()[k], v) for k, v in reference.items()) for e in tuned)
    assert all(not any(not th.equal(e.state_dict()[k], v) for k, v in reference.items() if "normalizer" in k)
               for e in tuned)  # the dataset's statistics stay
    assert set(_record(cfg, "sac/frozen/seed0")["encoder_change"].values()) == {0.0}
    assert min(_record(cfg, "sac/finetuned/seed0")["encoder_change"].values()) > 0


def test_the_control_fine_tunes_the_same_encoder_at_its_initial_weights(run, dataset_file):
    _, cfg, _, _ = run
    untrained = pathlib.Path(_record(cfg, "sac/finetuned_untrained/seed0")["encoder"]["path"])
    trained = pathlib.Path(_record(cfg, "sac/finetuned/seed0")["encoder"]["path"])
    assert untrained != trained
    u, t = BisimEncoder.load(untrained).state_dict(), BisimEncoder.load(trained).state_dict()
    assert u.keys() == t.keys()
    # the dataset's normalisation statistics are the trained encoder's; the weights are not
    assert all(th.equal(u[k], t[k]) for k in u if "normalizer" in k)
    assert any(not th.equal(u[k], t[k]) for k in u if "normalizer" not in k)
    # pretraining at learning rate 0: the weights are the seed's initial ones, whatever the steps
    longer = dropin.config_from_args(dropin.parser().parse_args(
        _args(untrained.parents[3], dataset_file, "--pretrain-steps", "30", "--work", str(cfg.work.parent / "work30"))))
    again = BisimEncoder.load(dropin.get_encoder(longer, 0, untrained=True)[0]).state_dict()
    assert all(th.equal(again[k], u[k]) for k in u)
    # and it is fine-tuned: the control's extractors moved away from the file
    assert min(_record(cfg, "sac/finetuned_untrained/seed0")["encoder_change"].values()) > 0
    assert _record(cfg, "sac/finetuned_untrained/seed0")["settings"]["encoder"]["pretrain"]["learning_rate"] == 0.0


def test_offline_to_online_starts_from_the_td3bc_models_policy(run):
    _, cfg, _, _ = run
    record = _record(cfg, "offline_to_online/td3bc_online/seed0")
    offline = record["offline"]["curve"]
    assert offline["steps"] == [0, 20, 40] and not record["offline"]["from_cache"]
    # the same eval seed: the online step-0 evaluation is the offline model's final one, episode for episode
    assert record["curve"]["returns"][0] == offline["returns"][-1]
    # and the cached offline model is that model
    model = TD3BC.load(next((cfg.work / "offline").rglob("*.zip")), device="cpu")
    assert dropin.evaluate(model, "Hopper-v5", 1, dropin.eval_seed(0)) == offline["returns"][-1]


def test_an_interrupted_offline_to_online_cell_restarts_from_the_cached_offline_model(run):
    _, cfg, _, _ = run
    name = "offline_to_online/td3bc_online/seed0"
    first = _record(cfg, name)
    (cfg.out / f"{name}.json").unlink()  # as if it had been interrupted in its online phase
    assert dropin.run_all([dropin.Cell("offline_to_online", "td3bc_online", 0)], cfg) == {name: "ran"}
    again = _record(cfg, name)
    assert again["offline"]["from_cache"] and again["offline"]["curve"] == first["offline"]["curve"]
    assert again["curve"] == first["curve"]  # the same online run


def test_the_report_has_one_row_per_variant_and_the_curves(run):
    _, cfg, _, _ = run
    md = dropin.report(cfg.out, cfg.out.parent / "report")
    text, per_seed = md.read_text().split("## Per seed")
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| variant")]
    assert [r.split(" | ")[0].lstrip("| ") for r in rows] == [dropin.VARIANT_LABELS[v] for v in (
        "scratch", "frozen", "finetuned", "finetuned_untrained", "td3bc_online", "td3_scratch")]
    assert all(" | 1 (0) | " in r for r in rows)  # one seed, shown
    record = _record(cfg, "sac/frozen/seed0")
    assert f"| {record['curve']['score_mean'][-1]:.1f} |" in rows[1]
    online = _record(cfg, "offline_to_online/td3bc_online/seed0")["curve"]["score_mean"]
    cells = rows[4].split(" | ")
    assert cells[2:4] == [f"{online[0]:.1f}", f"{min(online[1:]):.1f}"]  # at step 0, the lowest after it
    # the per-seed tables: a column per seed, each cell's own figures in it
    seed_rows = [line for line in per_seed.splitlines() if line.startswith("| ") and not line.startswith("| variant")]
    assert [r.split(" | ")[0].lstrip("| ") for r in seed_rows] == [r.split(" | ")[0].lstrip("| ") for r in rows]
    scores = record["curve"]["score_mean"]
    assert seed_rows[1] == (f"| {dropin.VARIANT_LABELS['frozen']} | {scores[-1]:.1f} / "
                            f"{sum(scores[-3:]) / 3:.1f} / {dropin.area(record['curve']):.1f} |")
    assert rows[1].split(" | ")[3] == f"{sum(scores[-3:]) / 3:.1f}"  # the last 3 evaluations' mean
    assert seed_rows[4].endswith(f"| {online[0]:.1f} / {min(online[1:]):.1f} / {online[-1]:.1f} |")
    assert per_seed.count("| variant | seed 0 |") == 2
    assert (md.parent / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_dry_run_lists_the_cells_and_their_cost_and_writes_nothing(tmp_path, dataset_file, capsys):
    assert dropin.main(_args(tmp_path, dataset_file, "--dry-run", "--seeds", "0,1")) == 0
    out = capsys.readouterr().out
    assert "12 of 12 cells left" in out
    assert all(f"{c.removesuffix('/seed0')}/seed{s}" in out for c in CELLS for s in (0, 1))
    total = float(re.search(r"total: ([0-9.]+) core-hours \(([0-9.]+) core-min\)", out).group(2))
    assert total > 0
    assert list(tmp_path.iterdir()) == []
    # the full protocol: 18 cells, several core-hours
    assert dropin.main(["--dry-run", "--out", str(tmp_path / "cells"), "--work", str(tmp_path / "work")]) == 0
    out = capsys.readouterr().out
    assert "18 of 18 cells left" in out and float(re.search(r"total: ([0-9.]+) core-hours", out).group(1)) > 5
    assert list(tmp_path.iterdir()) == []


def test_the_report_without_cells_says_so(tmp_path, capsys):
    assert dropin.main(["--report", "--out", str(tmp_path / "cells")]) == 0
    assert "No cells yet" in (tmp_path / "report.md").read_text()
    assert not (tmp_path / "curves.png").exists()
    assert "no cells yet" in capsys.readouterr().out


def test_unknown_experiments_and_variants_are_refused(capsys):
    assert dropin.main(["--dry-run", "--experiments", "ppo"]) == 2
    assert dropin.main(["--dry-run", "--experiments", "sac", "--variants", "td3_scratch"]) == 2
    assert "--variants" in capsys.readouterr().err
    assert [c.name for c in dropin.plan(["sac"], ["frozen"], [2, 0])] == ["sac/frozen/seed2", "sac/frozen/seed0"]


def test_the_sac_section_names_the_behaviour_runs_score_at_the_cells_last_step(tmp_path):
    log = tmp_path / "hopper.json"
    log.write_text(json.dumps({"eval_log": {"step": [10000, 20000, 30000], "mean_return": [17.5, 291.3, 270.4],
                                            "normalized_score": [1.2, 9.6, 8.9]}}))
    cells = [{"settings": {"steps": 25000}}, {"settings": {"steps": 20000}}]
    (line,) = dropin._reference_lines(cells, log)
    assert "scored 9.6 (return 291.3) at 20000 steps" in line  # the last logged step not beyond 25000
    assert dropin._reference_lines([{"settings": {"steps": 5000}}], log) == []  # no logged step that early
    assert dropin._reference_lines(cells, tmp_path / "missing.json") == []
    log.write_text(json.dumps({"medium": {}}))
    assert dropin._reference_lines(cells, log) == []
    # the committed log of the package's SAC run is the one the report reads
    ref = dropin.behaviour_reference()
    assert ref is not None and ref["steps"][0] == 10000 and len(ref["steps"]) == len(ref["score_mean"])


def test_the_lowest_score_after_the_start_skips_step_0():
    curve = {"steps": [0, 5, 10, 15], "score_mean": [33.1, 0.5, 13.6, 20.0], "return_mean": [1.0, 2.0, 3.0, 4.0]}
    assert dropin.lowest_after_start(curve) == 0.5
    assert dropin.lowest_after_start({**curve, "score_mean": [0.1, 5.0, 7.0, 6.0]}) == 5.0  # not step 0's 0.1
    assert dropin.lowest_after_start({"steps": [0], "score_mean": [3.0], "return_mean": [9.0]}) == 3.0


def test_the_estimate_takes_the_online_stage_from_the_finished_cells_of_the_same_settings(run):
    import dataclasses

    _, cfg, _, _ = run
    measured = dropin.measured_online_seconds(cfg)
    assert set(measured) == {tuple(c.split("/")[:2]) for c in CELLS}
    assert measured["sac", "scratch"] == _record(cfg, "sac/scratch/seed0")["learn_wall_s"]
    ((_, seconds),) = dropin.estimate([dropin.Cell("sac", "scratch", 1)], cfg)
    assert seconds == measured["sac", "scratch"]
    # cells finished with other settings do not count
    assert dropin.measured_online_seconds(dataclasses.replace(cfg, steps=cfg.steps * 2)) == {}


def test_the_mean_of_the_last_evaluations_takes_the_last_three_or_all():
    curve = {"steps": [0, 5, 10, 15], "score_mean": [1.0, 12.0, 59.0, 64.0], "return_mean": [0.0, 0.0, 0.0, 0.0]}
    assert dropin.last_mean(curve) == pytest.approx(45.0)
    assert dropin.last_mean({**curve, "steps": [0, 5], "score_mean": [1.0, 12.0]}) == pytest.approx(6.5)
