"""An env id read from a data file never reaches ``gym.make`` with a module part: ``"mod:Env-v0"`` would import
``mod`` (running its code), so such ids, and ids that are not registered, are refused with a named error."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from bad_data import ENV_ID, edit_minari_metadata, minari_folder, raw_d4rl, refused, small_dataset

from sb3_bisim.data import load_dataset, save_dataset
from sb3_bisim.data.envs import file_env_id_problem
from sb3_bisim.data.paths import METADATA_KEY

REPO = Path(__file__).resolve().parent.parent
#: a module that leaves a marker file when it is imported: the proof that code from a data file ran
HELPER = "import pathlib\npathlib.Path('IMPORTED').write_text('ran')\n"


def _with_env_id(path: Path, env_id: str) -> Path:
    """Rewrite the env id of our metadata record in ``path`` (an HDF5 file written by ``save_dataset``)."""
    with h5py.File(path, "r+") as file:
        record = json.loads(file[METADATA_KEY][()])
        record["env_id"] = env_id
        del file[METADATA_KEY]
        file.create_dataset(METADATA_KEY, data=json.dumps(record), dtype=h5py.string_dtype())
    return path


@pytest.fixture()
def hdf5_with(tmp_path):
    def make(env_id: str) -> Path:
        return _with_env_id(save_dataset(small_dataset(), tmp_path / "data.hdf5"), env_id)
    return make


@pytest.mark.parametrize("env_id", ["this:Pendulum-v1", "helpers:Pendulum-v1", "os:Pendulum-v1"])
def test_an_hdf5_env_id_with_a_module_part_is_refused(hdf5_with, env_id):
    path = hdf5_with(env_id)
    error = refused(path, path, f"{METADATA_KEY}', field 'env_id", "without a module part")
    assert repr(env_id) in str(error)


def test_an_hdf5_env_id_that_is_not_registered_is_refused(hdf5_with):
    path = hdf5_with("NoSuchEnv-v9")
    refused(path, path, f"{METADATA_KEY}', field 'env_id", "not registered")


def test_a_registered_env_id_is_still_read(hdf5_with):
    assert load_dataset(hdf5_with(ENV_ID)).env_id == ENV_ID


def test_an_npz_env_id_with_a_module_part_is_refused(tmp_path):
    path = tmp_path / "data.npz"
    np.savez(path, **raw_d4rl(), **{METADATA_KEY: np.array(json.dumps({"env_id": "this:Pendulum-v1"}))})
    refused(path, path, f"{METADATA_KEY}', field 'env_id", "without a module part")


def test_a_minari_env_spec_id_with_a_module_part_is_refused(tmp_path):
    folder = minari_folder(tmp_path / "m")
    meta = json.loads((folder / "data" / "metadata.json").read_text())
    meta.pop("sb3_bisim", None)  # a foreign Minari dataset: the id comes from its env_spec
    (folder / "data" / "metadata.json").write_text(json.dumps(meta))
    edit_minari_metadata(folder, env_spec=json.dumps({"id": "this:Pendulum-v1"}))
    refused(folder, folder / "data" / "metadata.json", "env_spec', field 'id", "without a module part")


def test_our_minari_record_with_a_module_part_is_refused(tmp_path):
    folder = minari_folder(tmp_path / "m")
    meta = json.loads((folder / "data" / "metadata.json").read_text())
    edit_minari_metadata(folder, sb3_bisim={**meta["sb3_bisim"], "env_id": "this:Pendulum-v1"})
    refused(folder, folder / "data" / "metadata.json", "sb3_bisim', field 'env_id", "without a module part")


def test_the_check_takes_registered_ids_only():
    assert file_env_id_problem("Hopper-v5") is None
    assert "module part" in file_env_id_problem("gymnasium.envs.mujoco:Hopper-v5")
    assert "not registered" in file_env_id_problem("Hopper-v99")


@pytest.mark.parametrize("command", ["train", "pretrain"])
def test_the_cli_does_not_import_the_module_a_data_file_names(hdf5_with, tmp_path, command):
    """The attack of the issue: a ``helpers.py`` beside the data and ``env_id`` 'helpers:...' in the file."""
    path = hdf5_with("helpers:Pendulum-v1")
    (tmp_path / "helpers.py").write_text(HELPER)
    steps = ["--steps", "2", "--batch-size", "4"]
    if command == "pretrain":
        steps += ["--objective", "simsr"]
    done = subprocess.run([sys.executable, "-m", "sb3_bisim", command, str(path), *steps, "--out", "run"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 2, done.stderr
    assert not (tmp_path / "IMPORTED").exists()
    assert not (tmp_path / "run").exists()
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "env_id" in lines[0] and "module part" in lines[0], done.stderr


def test_the_zen_of_python_is_not_printed(hdf5_with, tmp_path):
    path = hdf5_with("this:Pendulum-v1")
    done = subprocess.run([sys.executable, "-m", "sb3_bisim", "train", str(path), "--steps", "2", "--out",
                           str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert "Beautiful is better" not in done.stdout + done.stderr
