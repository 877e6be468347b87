"""Bad numbers on the command line (issue 43, item 6): NaN, infinities, negative values, seeds outside numpy's range
and unknown devices fail with exit 2 and one line naming the option, before any run folder is made."""

from __future__ import annotations

from pathlib import Path

import pytest
import test_cli_train
from test_run_folders_trust import assert_refused, sb3_bisim

from sb3_bisim.cli import main

# the tiny dataset and TD3BC run of test_cli_train (module fixtures: made once here too)
data_file, encoder_run, model_run = test_cli_train.data_file, test_cli_train.encoder_run, test_cli_train.model_run

#: (arguments after the subcommand's positional argument, the option the error must name)
TRAIN = [
    (["--alpha", "nan"], "--alpha"),
    (["--alpha", "inf"], "--alpha"),
    (["--alpha", "-1"], "--alpha"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**32)], "--seed"),
    (["--device", "gpu"], "--device"),
    (["--device", "cuda:one"], "--device"),
    (["--pretrain-objective", "simsr", "--pretrain-reward-scale", "nan"], "--pretrain-reward-scale"),
    (["--pretrain-objective", "mico", "--pretrain-reward-scale", "-0.5"], "--pretrain-reward-scale"),
]
PRETRAIN = [
    (["--learning-rate", "inf"], "--learning-rate"),
    (["--learning-rate", "nan"], "--learning-rate"),
    (["--reward-scale", "inf"], "--reward-scale"),
    (["--reward-scale", "-1"], "--reward-scale"),
    (["--gamma", "nan"], "--gamma"),
    (["--seed", "-3"], "--seed"),
    (["--device", "tpu"], "--device"),
]
EVALUATE = [
    (["--seed", "-1"], "--seed"),
    (["--device", "cuda:0:1"], "--device"),
]


def _refused_in_process(argv: list[str], option: str, out: Path, capsys) -> None:
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert option in err and "expected" in err, err
    assert not out.exists(), f"{argv}: a run folder was made"


@pytest.mark.parametrize("more, option", TRAIN)
def test_train_refuses_bad_numbers_before_the_run_folder(data_file, tmp_path, capsys, more, option):
    out = tmp_path / "out"
    argv = ["train", str(data_file), "--steps", "5", "--eval-freq", "-1", "--no-progress", "--out", str(out), *more]
    _refused_in_process(argv, option, out, capsys)


@pytest.mark.parametrize("more, option", PRETRAIN)
def test_pretrain_refuses_bad_numbers_before_the_run_folder(data_file, tmp_path, capsys, more, option):
    out = tmp_path / "out"
    argv = ["pretrain", str(data_file), "--steps", "5", "--no-progress", "--out", str(out), *more]
    _refused_in_process(argv, option, out, capsys)


@pytest.mark.parametrize("more, option", EVALUATE)
def test_evaluate_refuses_bad_numbers(model_run, tmp_path, capsys, more, option):
    out = tmp_path / "e.json"
    _refused_in_process(["evaluate", str(model_run / "model.zip"), "--episodes", "1", "--json", str(out), *more],
                        option, out, capsys)


def test_datasets_make_refuses_a_seed_out_of_range(tmp_path, capsys):
    out = tmp_path / "d.hdf5"
    _refused_in_process(["datasets", "make", "hopper-random-v5", "--size", "10", "--seed", "-1", "--out", str(out),
                         "--no-progress"], "--seed", out, capsys)


@pytest.mark.parametrize("more, option", [(["--alpha", "nan"], "--alpha"), (["--seed", "-1"], "--seed"),
                                          (["--device", "gpu"], "--device")])
def test_the_console_refuses_bad_numbers_in_one_line_and_makes_no_folder(data_file, tmp_path, more, option):
    out = tmp_path / "out"
    done = sb3_bisim("train", data_file, "--steps", "5", "--eval-freq", "-1", "--no-progress", "--out", out, *more)
    assert_refused(done, option, "expected")
    assert not out.exists()
