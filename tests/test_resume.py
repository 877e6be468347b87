"""Exact resume: SIGKILL a real run at a checkpoint, rerun it, and compare every tensor with an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch as th
from fixed_policy import collect_fixed_policy_dataset

from sb3_bisim import TD3BC
from sb3_bisim.data import save_dataset
from sb3_bisim.experiment import TrainConfig, rng_state, run_train, set_rng_state

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def data_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    dataset, _ = collect_fixed_policy_dataset("Hopper-v5", n=600, seed=0)
    path = tmp_path_factory.mktemp("resume_data") / "hopper_tiny.hdf5"
    save_dataset(dataset, path)
    return path


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "sb3_bisim", *args, "--no-progress"]


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0")


def _run(command: list[str]) -> None:
    done = subprocess.run(command, capture_output=True, text=True, env=_env(), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]


def _kill_when(command: list[str], marker: Path, timeout: float = 120.0) -> None:
    """Start ``command`` and SIGKILL it as soon as ``marker`` exists (a checkpoint has been written)."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env())
    deadline = time.monotonic() + timeout
    while not marker.exists():
        assert process.poll() is None, f"the run ended before its first checkpoint: {process.stderr.read()[-2000:]}"
        assert time.monotonic() < deadline, "no checkpoint in time"
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert process.returncode == -signal.SIGKILL, "the run finished before it could be killed: make it longer"


def _tensors(state: dict) -> dict[str, th.Tensor]:
    flat = {}
    for key, value in state.items():
        if isinstance(value, dict):
            flat.update({f"{key}.{k}": v for k, v in _tensors(value).items()})
        elif isinstance(value, th.Tensor):
            flat[key] = value
    return flat


def _assert_same_tensors(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> None:
    assert a.keys() == b.keys() and a
    different = [k for k in a if not th.equal(a[k], b[k])]
    assert not different, f"{len(different)} of {len(a)} tensors differ, e.g. {different[:5]}"


def _model_tensors(path: Path) -> dict[str, th.Tensor]:
    model = TD3BC.load(path, device="cpu")
    tensors = {f"policy.{k}": v for k, v in model.policy.state_dict().items()}
    for name in ("actor", "critic"):
        optimizer = getattr(model, name).optimizer.state_dict()
        tensors.update({f"{name}.optimizer.{k}": v for k, v in _tensors(optimizer).items()})
    return tensors


def test_rng_state_round_trips_through_json() -> None:
    state = json.loads(json.dumps(rng_state()))
    first = (th.rand(3), __import__("numpy").random.rand(3), __import__("random").random())
    set_rng_state(state)
    second = (th.rand(3), __import__("numpy").random.rand(3), __import__("random").random())
    assert th.equal(first[0], second[0]) and (first[1] == second[1]).all() and first[2] == second[2]


def test_train_killed_at_a_checkpoint_resumes_bit_identically(data_file: Path, tmp_path: Path) -> None:
    args = ["train", str(data_file), "--env", "Hopper-v5", "--steps", "1200", "--checkpoint-freq", "200",
            "--eval-freq", "200", "--eval-episodes", "1", "--batch-size", "32", "--log-interval", "100"]
    _run(_cli(*args, "--out", str(tmp_path / "straight")))
    interrupted = tmp_path / "interrupted"
    _kill_when(_cli(*args, "--out", str(interrupted)), interrupted / "checkpoint.zip")
    assert not (interrupted / "model.zip").exists()
    _run(_cli(*args, "--out", str(interrupted)))
    _assert_same_tensors(_model_tensors(tmp_path / "straight" / "model.zip"), _model_tensors(interrupted / "model.zip"))
    straight = json.loads((tmp_path / "straight" / "result.json").read_text())
    resumed = json.loads((interrupted / "result.json").read_text())
    assert resumed["resumed_at"] and resumed["resumed_at"][0] % 200 == 0
    assert resumed["eval"] == straight["eval"]  # the evaluations too: each one is seeded by its step
    assert not (interrupted / "checkpoint.zip").exists()


def test_pretrain_killed_at_a_checkpoint_resumes_bit_identically(data_file: Path, tmp_path: Path) -> None:
    args = ["pretrain", str(data_file), "--steps", "800", "--checkpoint-freq", "150", "--diagnostics-every", "100",
            "--log-interval", "50", "--batch-size", "32"]
    _run(_cli(*args, "--out", str(tmp_path / "straight")))
    interrupted = tmp_path / "interrupted"
    _kill_when(_cli(*args, "--out", str(interrupted)), interrupted / "checkpoint.pt")
    _run(_cli(*args, "--out", str(interrupted)))

    def encoder(folder: Path) -> dict[str, th.Tensor]:
        payload = th.load(folder / "encoder.pt", weights_only=True)
        target = {f"target.{k}": v for k, v in _tensors(payload["target_state_dict"]).items()}
        return {**_tensors(payload["state_dict"]), **target}

    _assert_same_tensors(encoder(tmp_path / "straight"), encoder(interrupted))
    straight = json.loads((tmp_path / "straight" / "diagnostics.json").read_text())
    resumed = json.loads((interrupted / "diagnostics.json").read_text())
    assert resumed["resumed_at"] and straight["curves"] == resumed["curves"]


def test_train_on_normalised_features_killed_at_a_checkpoint_resumes_bit_identically(data_file: Path,
                                                                                     tmp_path: Path) -> None:
    args = ["train", str(data_file), "--env", "Hopper-v5", "--pretrain-objective", "mico", "--pretrain-steps", "50",
            "--pretrain-terminal-mask", "--normalize-features", "--steps", "1200", "--checkpoint-freq", "200",
            "--eval-freq", "200", "--eval-episodes", "1", "--batch-size", "32", "--log-interval", "100",
            "--pretrain-batch-size", "32"]
    _run(_cli(*args, "--out", str(tmp_path / "straight")))
    interrupted = tmp_path / "interrupted"
    _kill_when(_cli(*args, "--out", str(interrupted)), interrupted / "checkpoint.zip")
    _run(_cli(*args, "--out", str(interrupted)))
    straight = _model_tensors(tmp_path / "straight" / "model.zip")
    assert any(k.endswith("feature_normalizer.mean") for k in straight)  # the statistics are in the policy
    _assert_same_tensors(straight, _model_tensors(interrupted / "model.zip"))
    assert json.loads((interrupted / "result.json").read_text())["resumed_at"]


def test_train_with_pretraining_killed_while_pretraining_resumes_bit_identically(data_file: Path, tmp_path: Path) -> None:
    args = ["train", str(data_file), "--env", "Hopper-v5", "--pretrain-objective", "simsr", "--pretrain-steps", "800",
            "--steps", "300", "--checkpoint-freq", "150", "--eval-freq", "150", "--eval-episodes", "1",
            "--batch-size", "32", "--log-interval", "50", "--pretrain-batch-size", "32"]
    _run(_cli(*args, "--out", str(tmp_path / "straight")))
    interrupted = tmp_path / "interrupted"
    _kill_when(_cli(*args, "--out", str(interrupted)), interrupted / "pretrain" / "checkpoint.pt")
    before_kill = json.loads((interrupted / "pretrain" / "diagnostics.json").read_text())["wall_time_s"]
    _run(_cli(*args, "--out", str(interrupted)))
    _assert_same_tensors(_model_tensors(tmp_path / "straight" / "model.zip"), _model_tensors(interrupted / "model.zip"))
    assert (interrupted / "encoder.pt").is_file()
    pretrain = json.loads((interrupted / "pretrain" / "diagnostics.json").read_text())
    assert pretrain["resumed_at"]
    # the pretraining's seconds count the killed attempt too, and reach the run's result
    result = json.loads((interrupted / "result.json").read_text())
    assert 0 < before_kill < pretrain["wall_time_s"] == result["pretrain_wall_time_s"]
    assert result["pretrain_resumed_at"] == pretrain["resumed_at"]


def test_a_run_folder_with_other_settings_is_refused_until_forced(data_file: Path, tmp_path: Path) -> None:
    config = TrainConfig(str(data_file), env_id="Hopper-v5", steps=30, eval_freq=-1, checkpoint_freq=10,
                         td3bc=dict(batch_size=16), device="cpu")
    out = tmp_path / "run"
    run_train(config, out)
    with pytest.raises(FileExistsError, match=r"already holds model\.zip"):
        run_train(config, out)
    (out / "model.zip").unlink()
    (out / "checkpoint.zip").write_bytes(b"left by a killed run")
    other = TrainConfig(str(data_file), env_id="Hopper-v5", steps=40, eval_freq=-1, device="cpu",
                        td3bc=dict(batch_size=16))
    with pytest.raises(ValueError, match="other settings"):
        run_train(other, out)
    assert run_train(other, out, force=True).model.num_timesteps == 40
