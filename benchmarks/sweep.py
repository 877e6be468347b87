"""The paper's learning-quality comparison as a resumable sweep over (dataset, variant, seed).

Each cell trains one variant on one dataset with one seed and writes one JSON file,
``<out>/<protocol>/<dataset>/<variant>/seed<k>.json`` (atomically: a temporary name renamed into place): the final
normalised score, the evaluation curve, the effective-dimension and residual curves of the pretraining, TD3BC's
training values (``train_curves``: bc_loss, q_mean, lambda, the losses), the wall time, the settings and the package
versions. A rerun skips the cells whose file exists, so an interrupted sweep goes
on where it stopped. ``benchmarks/report.py`` turns the files into a table and plots.

Variants (``VARIANTS``): ``td3bc`` (TD3+BC on raw states), ``simsr`` (expectile 0.5, raw rewards, c_r = 1),
``simsr_rs`` (min-max rewards, c_r = 1 - gamma), ``simsr_rs_ebs`` (RS and expectile 0.6), ``mico`` (expectile 0.5,
no RS), ``mico_ebs`` (expectile 0.7, no RS; the paper excludes MICo+RS), both MICo variants with terminal masking (a
departure from the paper: without it MICo diverges on hopper, see ``benchmarks/mico_stability.py``), and
``d3rlpy_td3bc`` (d3rlpy's TD3PlusBC on the same raw states, run in ``benchmarks/.venv-d3rlpy`` by
``benchmarks/d3rlpy_runner.py``; made by ``benchmarks/setup_d3rlpy.sh``, skipped with a message when it is missing).
``sb3_bisim.variants`` has the others: the appendix's ablations, the representation baselines (``curl``,
``driml``, ``homer``, ``inverse``, ``simsr_full``, ``mico_dyn``) and the ``_norm`` variants (TD3BC on the frozen
features normalised with their dataset mean and std; not the paper's) and ``random_encoder`` (the control: the
encoder of ``simsr_rs_ebs`` at its initial weights, frozen; not the paper's).

Pixel protocols: ``pixels`` (the paper's V-D4RL table in this package's MuJoCo-pixel form, 8 datasets
``{halfcheetah,walker2d}-{medium,medium-replay,medium-expert,expert}-pixels64-v5``, the 7 variants of
``sb3_bisim.variants.PIXEL_VARIANTS``; for a GPU) and
``pixels-smoke`` (32 px, 3000 hopper-medium transitions, a few hundred updates on a CPU: a SMOKE TEST whose scores
say nothing about learning; ``benchmarks/pixels_sweep.py`` runs it and writes its report). Their cells are DrQ+BC
runs of the same pipeline (``TrainConfig(algo="drqbc")``): run folders, checkpoints and exact resume as above.

Protocols (``PROTOCOLS``): ``mini`` (the default: 42 cells of 5 to 14 min
each (mean 9.5 min over the 42 cells run two at a time on 2 cores), 6.7 core-hours: about 3.4 hours on 2 cores;
it resumes cell by cell, and inside a cell from its last checkpoint), ``paper12`` (the paper's twelve datasets,
shortened), ``ablations``, ``representations`` (the baselines on four datasets), ``normalized`` (the ``_norm``
variants), ``controls`` (``random_encoder``: TD3BC on an untrained frozen encoder), ``horizon`` (SimSR+RS+EBS and
TD3BC on the two expert datasets for 200k TD3+BC steps), ``full`` (the paper's) and
``tiny`` (tests); ``--dry-run`` lists a protocol's cells and their cost.
A cell that another protocol ran with the same settings is copied (``reused_from``), not rerun, and so is a cell of
the same settings under another variant name (``simsr_rs_tau0.6`` is ``simsr_rs_ebs``; ``simsr_rs_cr0.01``, RS's
default c_r written out, is ``simsr_rs_tau0.5``), in any protocol or later in the same sweep; ``--reuse-only``
copies those and runs nothing. Datasets whose behaviour policy is not bundled yet are reported and skipped.

    python benchmarks/sweep.py [--protocol NAME] [--tiny] [--datasets a,b] [--variants a,b] [--seeds 0,1]
                               [--workers N] [--backend local|ray] [--ray-address auto] [--dry-run] [--reuse-only]
"""

from __future__ import annotations

import argparse
import csv
import ctypes
import dataclasses
import hashlib
import json
import multiprocessing
import os
import pathlib
import platform
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

import h5py
import numpy as np

from sb3_bisim.data.envs import ENV_TABLE
from sb3_bisim.data.generate import default_output, make_dataset
from sb3_bisim.data.loading import load_dataset
from sb3_bisim.data.pixels import default_pixel_output
from sb3_bisim.data.registry import DATASETS, PIXEL_DATASETS, available, retire_stale
from sb3_bisim.errors import OutputExistsError
from sb3_bisim.experiment import TrainConfig, finished_pretrain, run_pretrain, run_train
from sb3_bisim.utils import file_lock, write_json_atomically
from sb3_bisim.variants import ABLATIONS, ALL_VARIANTS, PIXEL_VARIANTS, Variant, canonical_settings, same_settings
from sb3_bisim.variants import VARIANTS as MAIN_VARIANTS

HERE = pathlib.Path(__file__).resolve().parent
#: where the cells' files go: ``<RESULTS>/<protocol>/<dataset>/<variant>/seed<k>.json``
RESULTS = HERE / "results" / "sweep"
#: d3rlpy's virtual environment (``benchmarks/setup_d3rlpy.sh``) and the script it runs
D3RLPY_PYTHON = HERE / ".venv-d3rlpy" / "bin" / "python"
D3RLPY_RUNNER = HERE / "d3rlpy_runner.py"

#: the variants (one table for the package, the zoo configs and the sweep): ``sb3_bisim.variants``
VARIANTS: dict[str, Variant] = {**ALL_VARIANTS, **PIXEL_VARIANTS}

_ENVS = tuple(ENV_TABLE)
_LEVELS = ("medium", "medium-replay", "medium-expert", "expert")
#: the cells of every variant of ``sb3_bisim.variants.VARIANTS`` on every dataset of a protocol
_ALL = tuple(MAIN_VARIANTS)


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The sizes of a sweep.

    :param name: the protocol's name (the results folder)
    :param datasets: dataset ids
    :param seeds: seeds of each (dataset, variant)
    :param dataset_size: transitions generated per dataset (None: the dataset's default size, e.g. 1M)
    :param pretrain_steps: gradient steps of the encoder's pretraining
    :param td3bc_steps: gradient steps of TD3+BC
    :param eval_freq: evaluate every this many TD3+BC steps
    :param eval_episodes: episodes per evaluation
    :param diagnostic_every: effective dimension and residual every this many pretraining steps
    :param note: one line saying how it differs from the paper
    :param checkpoint_every: save a cell's checkpoint every this many steps (a multiple of ``eval_freq``), so that
        an interrupted cell resumes there on rerun, exactly; None: cells restart from scratch
    :param final_eval_episodes: episodes of the final evaluation (None: ``eval_episodes``)
    :param variants: the variants run on every dataset (default: all of ``sb3_bisim.variants.VARIANTS``)
    :param extra: ``(variant, datasets)`` pairs: variants run on some datasets only
    :param dataset_sizes: ``(dataset, transitions)`` pairs overriding ``dataset_size``
    :param td3bc_kwargs: ``(name, value)`` pairs of model keyword arguments overriding the variants' (e.g. a smoke
        test's batch size and widths)
    :param pretrain_kwargs: ``(name, value)`` pairs of pretraining keyword arguments overriding the variants'
    :param smoke: a smoke test: its cells check that the pipeline runs, their scores say nothing about learning
    :param seconds_per_step: ``(pretraining, training)`` seconds per gradient step on one core, measured here, for
        the cost estimate of variants without finished cells (None: estimated from the other variants' cells)
    :param share_pretraining: the variants of one (dataset, seed) with the same pretraining settings train on one
        encoder, pretrained once by whichever cell comes first (the others wait for it), as the authors' code
        pretrains once and trains on it
    """

    name: str
    datasets: tuple[str, ...]
    seeds: tuple[int, ...]
    dataset_size: int | None
    pretrain_steps: int
    td3bc_steps: int
    eval_freq: int
    eval_episodes: int
    diagnostic_every: int
    note: str = ""
    checkpoint_every: int | None = None
    final_eval_episodes: int | None = None
    variants: tuple[str, ...] = _ALL
    extra: tuple[tuple[str, tuple[str, ...]], ...] = ()
    dataset_sizes: tuple[tuple[str, int], ...] = ()
    td3bc_kwargs: tuple[tuple[str, Any], ...] = ()
    pretrain_kwargs: tuple[tuple[str, Any], ...] = ()
    smoke: bool = False
    seconds_per_step: tuple[float, float] | None = None
    share_pretraining: bool = False

    def size_of(self, dataset: str) -> int | None:
        """Transitions generated for ``dataset``."""
        return dict(self.dataset_sizes).get(dataset, self.dataset_size)

    def variants_of(self, dataset: str) -> list[str]:
        """The variants run on ``dataset``."""
        return [*self.variants, *(v for v, datasets in self.extra if dataset in datasets and v not in self.variants)]

    def all_variants(self) -> list[str]:
        return [*self.variants, *(v for v, _ in self.extra if v not in self.variants)]

    def describe(self) -> str:
        size = "default size" if self.dataset_size is None else f"{self.dataset_size:,} transitions"
        return (f"protocol {self.name}: {len(self.datasets)} dataset(s) ({size}), seeds {list(self.seeds)}, "
                f"{self.pretrain_steps:,} pretraining + {self.td3bc_steps:,} TD3+BC steps, evaluation every "
                f"{self.eval_freq:,} steps over {self.eval_episodes} episode(s)" + (f"; {self.note}" if self.note else ""))


_PAPER12 = tuple(f"{env}-{level}-v5" for env in _ENVS for level in _LEVELS)
_PIXELS8 = tuple(f"{env}-{level}-pixels64-v5" for env in ("halfcheetah", "walker2d") for level in _LEVELS)
#: seconds per pretraining / DrQ+BC step (evaluations included) of a pixels-smoke cell on one core here: the cells
#: took 11 s (drqbc), 13 s and 15 s (pretrained) with ``python benchmarks/pixels_sweep.py --protocol pixels-smoke``
SMOKE_PRETRAIN_S, SMOKE_TRAIN_S = 0.07, 0.035
_FOUR = ("hopper-medium-v5", "walker2d-medium-v5", "halfcheetah-medium-replay-v5", "walker2d-medium-expert-v5")
#: the medium and expert datasets of D4RL's collection recipe (actions sampled from the behaviour policy)
_SAMPLED6 = tuple(f"{env}-{level}-sampled-v5" for env in _ENVS for level in ("medium", "expert"))
#: seconds per pretraining / TD3+BC step (evaluations included) at batch 128 on one core here, for the ``authors``
#: estimate before its first cell finishes: ``python benchmarks/speed_authors.py`` (its pretraining at batch 128 and
#: TD3BC at batch 128 with cached features, plus an evaluation of 10 episodes every 5000 steps; measured beside the
#: test suite on the second core, so an upper figure)
AUTHORS_PRETRAIN_S, AUTHORS_TRAIN_S = 0.0071, 0.0139

PROTOCOLS: dict[str, Protocol] = {
    "full": Protocol("full", _PAPER12, tuple(range(10)), None, 100_000, 1_000_000, 5000, 10, 1000,
                     note="the paper's protocol", checkpoint_every=50_000),
    "mini": Protocol("mini", ("halfcheetah-medium-v5", "hopper-medium-v5"), (0, 1, 2), 200_000, 10_000, 50_000, 5000, 5,
                     500, note="shortened from the paper's 12 datasets x 10 seeds, 1M transitions, 100k pretraining "
                     "+ 1M TD3+BC steps, 10 evaluation episodes", checkpoint_every=10_000,
                     variants=("td3bc", "simsr", "simsr_rs", "simsr_rs_ebs", "mico", "mico_ebs", "d3rlpy_td3bc")),
    "paper12": Protocol("paper12", _PAPER12, (0, 1, 2), 200_000, 10_000, 50_000, 10_000, 5, 500,
                        note="the paper's 12 datasets, shortened: 200k transitions (medium-expert 400k), 3 seeds, 10k "
                        "pretraining + 50k TD3+BC steps, 5 evaluation episodes every 10k steps and 10 at the end",
                        checkpoint_every=10_000, final_eval_episodes=10,
                        variants=("td3bc", "simsr_rs", "simsr_rs_ebs", "mico", "mico_ebs"),
                        extra=(("simsr", _FOUR), ("d3rlpy_td3bc", _FOUR)),
                        dataset_sizes=tuple((f"{env}-medium-expert-v5", 400_000) for env in _ENVS)),
    "ablations": Protocol("ablations", ("hopper-medium-v5", "walker2d-medium-replay-v5"), (0, 1, 2), 200_000, 10_000,
                          50_000, 10_000, 5, 500, note="the appendix's ablations at the paper12 sizes: expectile tau of "
                          "SimSR+RS, c_r with min-max rewards (c_r = 0.01 is simsr_rs_tau0.5), and the paper's "
                          "pipeline (TD3BC on the normalised rewards) against ours",
                          checkpoint_every=10_000, final_eval_episodes=10,
                          variants=(*ABLATIONS, "simsr_rs_ebs", "simsr_rs_ebs_paper")),
    "tiny": Protocol("tiny", ("hopper-random-v5",), (0, 1), 2000, 50, 50, 25, 1, 25, note="for tests only",
                     checkpoint_every=25),
    "representations": Protocol("representations", _FOUR, (0, 1, 2), 200_000, 10_000, 50_000, 10_000, 5, 500,
                                note="the paper's representation baselines (its table is on V-D4RL pixels; here on "
                                "states) at the paper12 steps: 200k transitions (medium-expert too), 3 seeds, 10k "
                                "pretraining + 50k TD3+BC steps, 5 evaluation episodes every 10k steps and 10 at the end; "
                                "and, not the paper's, mico_dyn_mean on walker2d-medium, where mico_dyn diverged",
                                checkpoint_every=10_000, final_eval_episodes=10,
                                variants=("curl", "driml", "homer", "inverse", "simsr_full", "mico_dyn", "simsr_rs_ebs",
                                          "td3bc"),
                                # not the paper's: mico_dyn's fix, where mico_dyn diverged
                                extra=(("mico_dyn_mean", ("walker2d-medium-v5",)),)),
    "normalized": Protocol("normalized", ("halfcheetah-medium-replay-v5", "halfcheetah-expert-v5", "hopper-medium-v5",
                                          "walker2d-medium-v5", "walker2d-expert-v5"), (0, 1, 2), 200_000, 10_000,
                           50_000, 10_000, 5, 500,
                           note="not the paper's: TD3BC on the frozen features normalised with their dataset mean and "
                           "std (the _norm variants) against the same encoders unnormalised (the paper12 cells, reused)"
                           ", where MICo or SimSR+RS+EBS fell below TD3BC in paper12 (walker2d-expert, added later, "
                           "the farthest: SimSR+RS+EBS's features have a per-dimension std of 0.05 there) and on two "
                           "where they did not; paper12's steps and evaluation",
                           checkpoint_every=10_000, final_eval_episodes=10,
                           variants=("mico_norm", "mico_ebs_norm", "simsr_rs_ebs_norm", "mico", "mico_ebs",
                                     "simsr_rs_ebs", "td3bc")),
    "controls": Protocol("controls", (*_FOUR, "halfcheetah-expert-v5", "walker2d-expert-v5"), (0, 1, 2), 200_000,
                         10_000, 50_000, 10_000, 5, 500,
                         note="not the paper's: TD3BC on simsr_rs_ebs's encoder at its initial weights, frozen "
                         "(random_encoder), against the trained encoder and raw states (the paper12 cells, reused), on "
                         "the four datasets of representations and the two expert ones where SimSR+RS+EBS failed; "
                         "paper12's sizes, steps and evaluation",
                         checkpoint_every=10_000, final_eval_episodes=10,
                         variants=("random_encoder", "simsr_rs_ebs", "td3bc"),
                         dataset_sizes=tuple((f"{env}-medium-expert-v5", 400_000) for env in _ENVS)),
    "horizon": Protocol("horizon", ("walker2d-expert-v5", "halfcheetah-expert-v5"), (0, 1, 2), 200_000, 10_000,
                        200_000, 10_000, 5, 500,
                        note="not the paper's: paper12's cells on the two expert datasets where SimSR+RS+EBS fell "
                        "farthest below TD3BC, trained 4x longer (200k TD3+BC steps; the paper's are 1M), to tell a "
                        "slow start from a lasting gap; 5 evaluation episodes every 10k steps and 10 at the end",
                        checkpoint_every=10_000, final_eval_episodes=10, variants=("simsr_rs_ebs", "td3bc")),
    "recipe": Protocol("recipe", _SAMPLED6, (0, 1, 2), 200_000, 10_000, 50_000, 10_000, 5, 500,
                       note="paper12's exact settings on the medium and expert datasets of D4RL's collection recipe "
                       "(actions sampled from the behaviour policy, the -sampled- ids), to tell the data's effect "
                       "from the scale's: set pair by pair against paper12's cells on the mean-action data",
                       checkpoint_every=10_000, final_eval_episodes=10, variants=("td3bc", "simsr_rs_ebs")),
    "authors": Protocol("authors", _SAMPLED6, (0, 1, 2), None, 100_000, 410_000, 5000, 10, 5000,
                        note="the authors' pipeline: 1M transitions of D4RL's collection recipe, 100k pretraining steps "
                        "and ~410k TD3+BC steps (their max_timesteps 5.1e5 minus 1e5), both at batch 128, expectile "
                        "0.6 with RS, 10 evaluation episodes every 5k steps; the three encoder variants of a dataset "
                        "and seed train on one pretrained encoder (raw rewards, simsr_rs_ebs, later: --variants)",
                        checkpoint_every=10_000, variants=("td3bc", "simsr_rs_ebs_paper", "simsr_rs_ebs_norm"),
                        td3bc_kwargs=(("batch_size", 128),), pretrain_kwargs=(("batch_size", 128),),
                        seconds_per_step=(AUTHORS_PRETRAIN_S, AUTHORS_TRAIN_S), share_pretraining=True),
    # the pixel half: DrQ+BC cells (sb3_bisim.variants.PIXEL_VARIANTS); seconds_per_step from PIXELS.md's
    # measurements here (one thread, batch 256, 64 px) and from a smoke cell (32 px, batch 32, widths 64)
    "pixels": Protocol("pixels", _PIXELS8, (0, 1, 2), 100_000, 100_000, 550_000, 50_000, 10, 10_000,
                       note="the paper's V-D4RL table in MuJoCo-pixel form: 64 px, 100k transitions, 100k pretraining "
                       "steps, V-D4RL's 550k DrQ+BC updates, 10 evaluation episodes every 50k; for a GPU",
                       checkpoint_every=50_000, variants=tuple(PIXEL_VARIANTS), seconds_per_step=(1.2, 1.3)),
    "pixels-smoke": Protocol("pixels-smoke", ("hopper-medium-pixels32-v5",), (0,), 3000, 100, 300, 150, 2, 50,
                             note="SMOKE TEST ONLY: 32 px, 3000 transitions, 100 pretraining steps, 300 updates, batch "
                             "32, widths 64; the numbers say nothing about learning", checkpoint_every=150,
                             variants=tuple(PIXEL_VARIANTS),
                             td3bc_kwargs=(("batch_size", 32), ("policy_kwargs", {"net_arch": [64, 64]})),
                             pretrain_kwargs=(("batch_size", 32), ("encoder_kwargs", {"features_dim": 64})),
                             smoke=True, seconds_per_step=(SMOKE_PRETRAIN_S, SMOKE_TRAIN_S)),
}


# ----------------------------------------------------------------------------- cells
@dataclasses.dataclass(frozen=True)
class Cell:
    """One (dataset, variant, seed) of a protocol, with the dataset file it trains on.

    :param protocol: the protocol
    :param dataset: the dataset id
    :param variant: a key of ``VARIANTS``
    :param seed: the seed
    :param dataset_path: the dataset file (made by the sweep before any cell runs)
    :param out_root: the results root (``RESULTS`` by default)
    :param dataset_size: the transitions ``dataset_path`` was generated with (a worker that does not see the file,
        e.g. on another Ray node, generates it from the same id, size and seed 0: the same bytes with the same mujoco
        release and CPU; the cell records its file's digest, ``settings.dataset_sha256``)
    """

    protocol: Protocol
    dataset: str
    variant: str
    seed: int
    dataset_path: str
    out_root: str
    dataset_size: int | None = None

    @property
    def path(self) -> pathlib.Path:
        return result_path(self.out_root, self.protocol.name, self.dataset, self.variant, self.seed)


def result_path(out_root: str | os.PathLike, protocol: str, dataset: str, variant: str, seed: int) -> pathlib.Path:
    """``<out_root>/<protocol>/<dataset key>/<variant>/seed<seed>.json`` (see :func:`dataset_key`), always inside
    ``out_root``."""
    root = pathlib.Path(out_root)
    path = root / protocol / dataset_key(dataset) / variant / f"seed{seed}.json"
    if not path.resolve().is_relative_to(root.resolve()):
        raise ValueError(f"cell {protocol}/{dataset}/{variant}/seed{seed}: its result path {path} leaves --out {root}")
    return path


def is_finished(path: pathlib.Path) -> bool:
    """Whether a cell's file exists and holds a final score (a file is only ever written whole)."""
    try:
        return "final_normalized_score" in json.loads(path.read_text())
    except (OSError, ValueError):
        return False


#: the protocol fields a cell's result depends on (the others, e.g. its lists of datasets, seeds and variants, or the
#: checkpoint interval, which exact resume makes irrelevant, do not)
CELL_FIELDS = ("pretrain_steps", "td3bc_steps", "eval_freq", "eval_episodes", "diagnostic_every", "final_eval_episodes",
               "td3bc_kwargs", "pretrain_kwargs", "smoke")


def cell_signature(protocol: dict[str, Any], dataset: str, variant: dict[str, Any], seed: int) -> dict[str, Any]:
    """What a cell's result depends on, as JSON: the dataset and its size, the variant's definition
    (:func:`~sb3_bisim.variants.canonical_settings`: a None c_r as the value it gives), the seed and the protocol's
    :data:`CELL_FIELDS` (``protocol`` as ``dataclasses.asdict`` gives it, or as a cell file records it)."""
    # a field a cell file predates has its default (e.g. td3bc_kwargs, which older files do not record)
    defaults = {f.name: f.default for f in dataclasses.fields(Protocol)}
    size = dict((k, v) for k, v in protocol.get("dataset_sizes") or ()).get(dataset, protocol["dataset_size"])
    return json.loads(json.dumps({"dataset": dataset, "dataset_size": size, "variant": canonical_settings(variant),
                                  "seed": seed,
                                  **{k: protocol.get(k, defaults[k]) for k in CELL_FIELDS}}))


def _signature(cell: Cell) -> dict[str, Any]:
    """:func:`cell_signature` of a planned cell."""
    return cell_signature(dataclasses.asdict(cell.protocol), cell.dataset, VARIANTS[cell.variant].as_dict(), cell.seed)


def find_same_cell(cell: Cell) -> pathlib.Path | None:
    """A finished cell under the same results root whose result this cell would reproduce (equal
    :func:`cell_signature`: same dataset and size, variant settings, seed, steps and evaluation), or None: the same
    variant in another protocol, else a variant of the same settings under another name
    (:func:`~sb3_bisim.variants.same_settings`: ablations' ``simsr_rs_tau0.6`` is ``simsr_rs_ebs``) in any protocol.
    A copy (``reused_from``) is never a source."""
    want = _signature(cell)
    candidates = [(other, variant) for variant in same_settings(cell.variant, VARIANTS) for other in PROTOCOLS
                  if (other, variant) != (cell.protocol.name, cell.variant)]
    for other, variant in candidates:
        path = result_path(cell.out_root, other, cell.dataset, variant, cell.seed)
        try:
            record = json.loads(path.read_text())
            settings = record["settings"]
            if "final_normalized_score" in record and "reused_from" not in record and cell_signature(
                    settings["protocol"], record["dataset"], settings["variant"], record["seed"]) == want:
                return path
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def reuse_cell(cell: Cell, source: pathlib.Path) -> None:
    """Write ``cell``'s file as a copy of the equal cell ``source`` (:func:`find_same_cell`), saying so in
    ``reused_from`` and recording this protocol (and this cell's variant name, where the source's variant has the
    same settings under another) in it; its wall time stays the source's."""
    record = json.loads(source.read_text())
    record.update(protocol=cell.protocol.name, variant=cell.variant, reused_from=str(source.relative_to(cell.out_root)))
    record["settings"] = {**record["settings"], "protocol": dataclasses.asdict(cell.protocol),
                          "protocol_description": cell.protocol.describe()}
    write_json_atomically(cell.path, record)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``): float results of the same
    cell can differ in rounding between CPUs (MKL and oneDNN pick kernels by instruction set), and MICo's pretraining
    amplifies such differences, so a cell records where it ran."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_versions() -> dict[str, str]:
    import gymnasium
    import mujoco
    import numpy
    import stable_baselines3
    import torch

    import sb3_bisim

    return {"python": platform.python_version(), "sb3_bisim": sb3_bisim.__version__, "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "gymnasium": gymnasium.__version__,
            "numpy": numpy.__version__, "mujoco": mujoco.__version__}


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True, check=True,
                              timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _single_thread() -> None:
    """One core per cell: torch and the BLAS libraries single-threaded."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    import torch

    torch.set_num_threads(1)


def run_folder(cell: Cell) -> pathlib.Path:
    """A cell's run folder while it runs (``seed<k>.run/``: its checkpoint and logs; removed when the cell is done)."""
    return cell.path.with_suffix(".run")


def train_config(cell: Cell) -> TrainConfig:
    """The cell as a :class:`~sb3_bisim.experiment.TrainConfig`."""
    p = cell.protocol
    variant = VARIANTS[cell.variant]
    pretrain = None
    if variant.pretrain is not None:
        pretrain = dict(variant.pretrain, steps=p.pretrain_steps, diagnostics_every=p.diagnostic_every,
                        **dict(p.pretrain_kwargs))
    # a pixel variant is a DrQ+BC run of the same pipeline
    return TrainConfig(cell.dataset_path, steps=p.td3bc_steps, pretrain=pretrain,
                       td3bc={**variant.td3bc, **dict(p.td3bc_kwargs)}, seed=cell.seed, eval_freq=p.eval_freq,
                       eval_episodes=p.eval_episodes, final_eval_episodes=p.final_eval_episodes,
                       log_interval=min(1000, p.td3bc_steps), checkpoint_freq=p.checkpoint_every or 0, device="cpu",
                       algo="drqbc" if variant.backend == "drqbc" else "td3bc")


#: at most this many rows of a cell's training values are kept in its record (evenly spaced; the last always)
TRAIN_CURVE_ROWS = 200
#: ``train/*`` columns that describe the schedule, not the training
_SCHEDULE_COLUMNS = ("train/learning_rate", "train/n_updates")


def train_curves(progress: pathlib.Path, max_rows: int = TRAIN_CURVE_ROWS) -> dict[str, list[float]]:
    """The training values of a run's SB3 ``progress.csv`` against its steps, for the cell's record (the run folder
    is removed when the cell is done): ``{"steps": [...], "bc_loss": [...], "q_mean": [...], ...}``, one entry per
    ``train/*`` column but the schedule's, 6 significant digits.

    Each row is SB3's mean over the updates since the previous dump (the log interval's and each evaluation's, so a
    step can appear twice); a row without training values is skipped, and a column missing from a row holds None.
    More than ``max_rows`` rows are thinned evenly, keeping the first and the last. No file: ``{}``.
    """
    try:
        with open(progress, newline="") as file:
            rows = list(csv.DictReader(file))
    except FileNotFoundError:
        return {}
    columns = sorted({c for row in rows for c in row if c and c.startswith("train/") and c not in _SCHEDULE_COLUMNS})
    rows = [r for r in rows if r.get("time/total_timesteps") and any(r.get(c) for c in columns)]
    if len(rows) > max_rows:
        picks = np.unique(np.linspace(0, len(rows) - 1, max_rows).round().astype(int))
        rows = [rows[i] for i in picks]
    curves: dict[str, list[Any]] = {"steps": [int(float(r["time/total_timesteps"])) for r in rows]}
    for column in columns:
        curves[column.removeprefix("train/")] = [float(f"{float(r[column]):.6g}") if r.get(column) else None
                                                  for r in rows]
    return curves


def shared_pretraining_folder(cell: Cell, pretrain: dict[str, Any]) -> pathlib.Path:
    """The run folder of the encoder that the cells of ``cell``'s dataset and seed with these pretraining settings
    share (``share_pretraining``): ``<out>/<protocol>/<dataset>/pretrained-<sha of the settings>-seed<k>.run``."""
    key = hashlib.sha256(json.dumps(pretrain, sort_keys=True, default=str).encode()).hexdigest()[:12]
    return cell.path.parent.parent / f"pretrained-{key}-seed{cell.seed}.run"


def _shared_encoder(cell: Cell, config: TrainConfig) -> tuple[pathlib.Path, dict[str, Any], float | None]:
    """Pretrain the shared encoder of ``cell`` unless a sibling cell did (one at a time: the others wait on its lock);
    return its file, its diagnostics' curves and its wall time."""
    folder = shared_pretraining_folder(cell, config.pretrain or {})
    with file_lock(folder):
        curves = finished_pretrain(folder)
        if curves is None:  # a run killed mid-way resumes from its checkpoint
            run_pretrain(config.pretrain_config(), folder)
            curves = finished_pretrain(folder) or {}
    sidecar = json.loads((folder / "diagnostics.json").read_text())
    return folder / "encoder.pt", curves, sidecar.get("wall_time_s")


def _run_sb3_bisim(cell: Cell) -> dict[str, Any]:
    config = train_config(cell)
    shared = None
    if cell.protocol.share_pretraining and config.pretrain is not None:
        shared = _shared_encoder(cell, config)
        # the same run as pretraining inline (run_train pretrains into a file and trains on it too), once
        config = dataclasses.replace(config, pretrain=None, encoder=str(shared[0]))
    # a cell interrupted mid-way resumes from its checkpoint, bit-identically (sb3_bisim.experiment)
    result = run_train(config, run_folder(cell))
    record: dict[str, Any] = {"eval": result.evaluations, "pretrain_settings": train_config(cell).pretrain,
                              **(shared[1] if shared is not None else result.diagnostics),
                              "td3bc_wall_time_s": result.wall_time_s,
                              # bc_loss, q_mean, lambda, ...: what the final score alone cannot say
                              "train_curves": train_curves(run_folder(cell) / "progress.csv")}
    if shared is not None:
        # its wall time counts in each cell that shares it: a cell's record stays the cost of running it alone
        record.update(pretrain_shared=shared[0].parent.name, pretrain_wall_time_s=shared[2])
        result.pretrain_wall_time_s = shared[2]
    elif config.pretrain is not None:
        record["pretrain_wall_time_s"] = result.pretrain_wall_time_s
    if record["pretrain_settings"] is None or result.pretrain_wall_time_s is not None:
        # both stages' seconds, earlier (interrupted) attempts included
        record["cell_wall_time_s"] = (result.pretrain_wall_time_s or 0.0) + result.wall_time_s
    if config.algo != "td3bc":  # the model's real settings (the record's "td3bc" entry describes TD3BC's defaults)
        record.update(algo=config.algo, model_settings=config.td3bc)
    if result.resumed_at:
        record["resumed_at"] = result.resumed_at
    if result.pretrain_resumed_at:
        record["pretrain_resumed_at"] = result.pretrain_resumed_at
    return record


def _run_d3rlpy(cell: Cell, python: str | os.PathLike) -> dict[str, Any]:
    p = cell.protocol
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "result.json"
        command = [str(python), str(D3RLPY_RUNNER), cell.dataset_path, "--steps", str(p.td3bc_steps),
                   "--eval-freq", str(p.eval_freq), "--eval-episodes", str(p.eval_episodes), "--seed", str(cell.seed),
                   "--threads", "1", "--json", str(out)]
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        completed = subprocess.run(command, capture_output=True, text=True, env=env)
        if completed.returncode != 0 or not out.exists():
            raise RuntimeError(f"d3rlpy runner failed (exit {completed.returncode}): {' '.join(command)}\n"
                               f"{completed.stderr[-4000:]}")
        runner = json.loads(out.read_text())
    return {"eval": {"steps": runner["timesteps"], "normalized_scores": runner["normalized_scores"],
                     "mean_returns": runner["mean_returns"]},
            "d3rlpy_versions": runner["versions"], "pretrain_settings": None}


def _ensure_dataset(cell: Cell) -> None:
    """Generate the cell's dataset file where this worker does not see it (same id, size and seed; the same bytes with the
    same mujoco release and CPU)."""
    if os.path.exists(cell.dataset_path):
        return
    if cell.dataset not in DATASETS and cell.dataset not in PIXEL_DATASETS:
        raise FileNotFoundError(f"{cell.dataset_path}: dataset file not found on {platform.node()}")
    try:
        make_dataset(cell.dataset, size=cell.dataset_size, seed=0, out=cell.dataset_path, progress_bar=False)
    except OutputExistsError:  # another worker on this machine made it meanwhile
        pass


def write_outcome(cell: Cell, outcome: dict[str, Any]) -> None:
    """Write a cell's record (``seed<k>.json``) or its failure (``seed<k>.failed.json``, replaced by a later success)."""
    failed = cell.path.with_suffix(".failed.json")
    if outcome["status"] == "done":
        write_json_atomically(cell.path, outcome["record"])
        failed.unlink(missing_ok=True)
    else:
        write_json_atomically(failed, {k: v for k, v in outcome.items() if k != "record"})


def claim_path(cell: Cell) -> pathlib.Path:
    """``seed<k>.claim``: which process runs the cell now (host, pid, start time)."""
    return cell.path.with_suffix(".claim")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def try_claim(cell: Cell) -> str | None:
    """Claim a cell for this process (a file made with ``O_EXCL``); None when claimed, else who holds it.

    Several sweeps over one results folder (a second one started to use more cores, or one on another machine
    with the folder shared) then never run the same cell twice. A claim of a dead process on this host is stale
    and taken over; a claim from another host is respected (delete ``seed<k>.claim`` by hand if that run died).
    """
    path = claim_path(cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"host": platform.node(), "pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                holder = json.loads(path.read_text())
            except (OSError, ValueError):
                holder = {}
            if holder.get("host") == me["host"] and isinstance(holder.get("pid"), int) and not _pid_alive(holder["pid"]):
                path.unlink(missing_ok=True)  # stale: that process died
                continue
            return f"{holder.get('host', '?')} pid {holder.get('pid', '?')} since {holder.get('started', '?')}"
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return None
    return "a claim that keeps coming back"


def run_cell(cell: Cell, d3rlpy_python: str | None = None, write: bool = True, rerun: bool = False) -> dict[str, Any]:
    """Train and evaluate one cell and write its JSON file; return a short summary.

    With ``write``, a cell that another process finished (unless ``rerun``) or claimed (:func:`try_claim`) since the
    sweep was planned is skipped.

    :param cell: the cell
    :param d3rlpy_python: the d3rlpy venv's interpreter (default ``D3RLPY_PYTHON``)
    :param write: write the cell's file here; with False the summary carries the record under ``"record"`` for the
        caller to write (the Ray backend writes on the driver, so workers need no shared filesystem)
    :param rerun: run it even when its file holds a result (``--force``)
    :return: ``{"cell": ..., "status": "done" | "failed" | "skipped", "final_normalized_score": ...,
        "wall_time_s": ...}`` (``"traceback"`` when failed, ``"reason"`` when skipped)
    """
    name = f"{cell.dataset}/{cell.variant}/seed{cell.seed}"
    if not write:
        return _run_cell(cell, name, d3rlpy_python, write)
    if not rerun and is_finished(cell.path):
        return {"cell": name, "status": "skipped", "reason": "finished meanwhile by another process"}
    holder = try_claim(cell)
    if holder is not None:
        return {"cell": name, "status": "skipped", "reason": f"claimed by {holder}"}
    try:
        # a cell of the same settings that finished since the sweep was planned (e.g. simsr_rs_tau0.5 before
        # simsr_rs_cr0.01 of the same sweep) is copied, not rerun
        source = None if rerun else find_same_cell(cell)
        if source is not None:
            reuse_cell(cell, source)
            return {"cell": name, "status": "skipped",
                    "reason": f"the same cell as {source.relative_to(cell.out_root)}, copied"}
        return _run_cell(cell, name, d3rlpy_python, write)
    finally:
        claim_path(cell).unlink(missing_ok=True)


def dataset_digest(path: str | os.PathLike, rows: int = 65536) -> str:
    """SHA-256 of a dataset file's contents: for HDF5 that of its arrays (every dataset in the file, sorted by name;
    the same figure as :func:`sb3_bisim.data.generate.arrays_hash`, read ``rows`` rows at a time, so a pixel file
    need not fit in memory; not the attributes or the file's layout, which h5py may write differently), else that of
    the file's bytes. A cell records it, so a cell run on a regenerated file can be told from one on other bytes."""
    path = pathlib.Path(path)
    digest = hashlib.sha256()
    if path.suffix in (".hdf5", ".h5"):
        with h5py.File(path, "r") as f:
            names: list[str] = []
            f.visititems(lambda name, item: names.append(name) if isinstance(item, h5py.Dataset) else None)
            for name in sorted(names):
                data = f[name]
                digest.update(name.encode())
                digest.update(str(data.dtype).encode() + str(data.shape).encode())
                if data.shape == ():
                    digest.update(np.ascontiguousarray(data[()]).tobytes())
                    continue
                for start in range(0, data.shape[0], rows):
                    digest.update(np.ascontiguousarray(data[start:start + rows]).tobytes())
        return digest.hexdigest()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def dataset_card(dataset_id: str, path: str | os.PathLike) -> dict[str, Any]:
    """What a protocol's cells trained on: a dataset file's size, its data's mean return and normalised score
    (``OfflineDataset.summary``), its digest (:func:`dataset_digest`) and the versions that made it (generated
    files record them). The report sets each cell's recorded digest against it.

    :param dataset_id: the id (or file) the protocol names
    :param path: the file the sweep found or made for it
    """
    data = load_dataset(path)
    summary = data.summary()
    return {"dataset": dataset_id, "file": pathlib.Path(path).name, "sha256": dataset_digest(path),
            **{key: summary[key] for key in ("transitions", "episodes", "mean_return", "normalized_score")},
            "versions": data.metadata.get("versions"),
            # the collection recipe of a generated file that names one (the mean recipe's files name none)
            **({"recipe": data.metadata["recipe"]} if "recipe" in data.metadata else {})}


def record_dataset(out_root: str | os.PathLike, protocol: str, dataset_id: str, path: str | os.PathLike) -> str:
    """Write ``<out>/<protocol>/<dataset>/dataset.json`` (:func:`dataset_card` and the CPU it is recorded on) unless
    it already says the same.

    The same generator, policy file and seed give other bytes on another CPU or MuJoCo release (rounding, which the
    rollouts amplify; :func:`sb3_bisim.data.generate.generator_versions`), so a sweep that moves between machines
    meets more than one version of a dataset's file. The card describes the file found now and keeps each version it
    replaced under ``earlier`` (newest first, one entry per digest), so that the report can count the cells of each.

    :return: what happened, for the log (a changed digest names both)
    """
    target = pathlib.Path(out_root) / protocol / dataset_key(dataset_id) / "dataset.json"
    card = {**dataset_card(dataset_id, path), "cpu": cpu_model()}
    try:
        old = json.loads(target.read_text())
    except (OSError, ValueError):
        old = None
    versions: list[dict[str, Any]] = []
    if isinstance(old, dict):
        versions = [{key: value for key, value in old.items() if key != "earlier"}]
        versions += [entry for entry in old.get("earlier") or [] if isinstance(entry, dict)]
    earlier: list[dict[str, Any]] = []
    for entry in versions:
        if isinstance(entry.get("sha256"), str) and entry["sha256"] not in {card["sha256"], *(e["sha256"] for e in earlier)}:
            earlier.append(entry)
    if earlier:
        card["earlier"] = earlier
    if old == card:
        return f"card {target} up to date"
    write_json_atomically(target, card)
    if isinstance(old, dict) and old.get("sha256") != card["sha256"]:
        return (f"card {target} replaced: the file's digest is {card['sha256'][:12]}, the card said "
                f"{str(old.get('sha256'))[:12]} (kept under 'earlier'; the report counts the cells of each)")
    return f"card {target} written"


def _cpu_seconds() -> float:
    """CPU seconds of this process and its waited-for children (the d3rlpy runner) so far."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def _run_cell(cell: Cell, name: str, d3rlpy_python: str | None, write: bool) -> dict[str, Any]:
    _single_thread()
    start, cpu_start = time.perf_counter(), _cpu_seconds()
    try:
        _ensure_dataset(cell)
        if VARIANTS[cell.variant].backend == "d3rlpy":
            result = _run_d3rlpy(cell, d3rlpy_python or D3RLPY_PYTHON)
        else:
            result = _run_sb3_bisim(cell)
    except Exception:
        failure = {"cell": name, "status": "failed", "traceback": traceback.format_exc(), "host": platform.node()}
        if write:
            write_outcome(cell, failure)
        return failure
    # the stages' own accumulated seconds when known (a resumed cell's earlier attempts count), else this attempt's
    wall = result.pop("cell_wall_time_s", None) or time.perf_counter() - start
    scores = result["eval"]["normalized_scores"]
    payload = {
        "protocol": cell.protocol.name, "dataset": cell.dataset, "variant": cell.variant, "seed": cell.seed,
        "final_normalized_score": float(scores[-1]) if scores else None,
        **result,
        "wall_time_s": wall,
        # this attempt's CPU time: the cost of a cell whatever else shared the cores (its wall time is not then)
        "cpu_time_s": _cpu_seconds() - cpu_start,
        "settings": {"protocol": dataclasses.asdict(cell.protocol), "protocol_description": cell.protocol.describe(),
                     "variant": VARIANTS[cell.variant].as_dict(), "dataset_path": cell.dataset_path,
                     "dataset_sha256": dataset_digest(cell.dataset_path),
                     "td3bc": {"alpha": 2.5, "batch_size": 256, "learning_rate": 3e-4, "net_arch": [256, 256],
                               "gamma": 0.99, "tau": 0.005, "policy_delay": 2, "observation_eps": 1e-3}},
        "versions": package_versions(),
        "git_commit": git_commit(),
        "host": platform.node(),
        "cpu": cpu_model(),
        "niceness": os.nice(0) if hasattr(os, "nice") else None,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    summary = {"cell": name, "status": "done", "final_normalized_score": payload["final_normalized_score"],
               "wall_time_s": wall, "record": payload}
    if write:
        write_outcome(cell, summary)
        del summary["record"]
    shutil.rmtree(run_folder(cell), ignore_errors=True)
    return summary


# ----------------------------------------------------------------------------- planning
def dataset_key(dataset: str) -> str:
    """The name of a dataset's folder in the results: a registry id itself, a file a safe name inside ``--out``.

    A file's key is its stem with every character outside ``[A-Za-z0-9._-]`` replaced, plus 8 hex digits of the hash of
    its absolute path (two files of one name do not share a folder), e.g. ``file-hopper_tiny-1a2b3c4d``.
    """
    if dataset in DATASETS or dataset in PIXEL_DATASETS:
        return dataset
    path = pathlib.Path(dataset).expanduser().resolve()
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", path.stem).strip("._") or "dataset"
    return f"file-{stem[:60]}-{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"


def prepare_dataset(dataset_id: str, size: int | None) -> tuple[str | None, str]:
    """Make (or find) the dataset file of a cell, once, before the cells run.

    :param dataset_id: a generated id, or a dataset file path
    :param size: transitions to generate (None: the id's default size)
    :return: ``(path, message)``; path None when the dataset cannot be made yet (no bundled behaviour policy)
    """
    pixels = dataset_id in PIXEL_DATASETS  # a state dataset rendered again (sb3_bisim.data.pixels)
    if dataset_id not in DATASETS and not pixels:
        if pathlib.Path(dataset_id).exists():
            return str(pathlib.Path(dataset_id).resolve()), f"a file (results under {dataset_key(dataset_id)}/)"
        raise ValueError(f"--datasets {dataset_id}: neither a generated dataset id ({', '.join(DATASETS)}, or a pixel "
                         "id {env}-{level}-pixels{32,64,84}-v5) nor a file")
    if not available(dataset_id):
        return None, "its behaviour policy is not bundled yet (sb3_bisim/data/policies): skipped"
    path = default_pixel_output(dataset_id, size, 0) if pixels else default_output(dataset_id, size, 0)
    stale = retire_stale(dataset_id, path)
    if path.exists():
        return str(path), f"cached at {path}"
    try:
        make_dataset(dataset_id, size=size, seed=0, out=path, progress_bar=False)
    except OutputExistsError:  # another sweep made it meanwhile
        return str(path), f"made by another process at {path}"
    return str(path), f"generated at {path}" + (f" (the cached file was out of date: {stale})" if stale else "")


def plan(protocol: Protocol, datasets: Iterable[str], variants: Iterable[str] | None, seeds: Iterable[int],
         dataset_paths: dict[str, str], out_root: str | os.PathLike) -> list[Cell]:
    """The cells, seed first (every variant gets seed 0 before any gets seed 1, so a partial sweep is balanced).

    :param variants: the variants to run (None: the protocol's, per dataset); a dataset only gets those of them that the
        protocol runs on it, unless the protocol does not list the variant at all
    """
    chosen = None if variants is None else list(variants)
    cells = []
    for seed in seeds:
        for dataset in datasets:
            if dataset not in dataset_paths:
                continue
            own = protocol.variants_of(dataset)
            names = own if chosen is None else [v for v in chosen if v in own or v not in protocol.all_variants()]
            cells += [Cell(protocol, dataset, v, seed, dataset_paths[dataset], str(out_root), protocol.size_of(dataset))
                      for v in names]
    return cells


def estimate_cost(cells: Sequence[Cell], out_root: str | os.PathLike) -> tuple[float, str]:
    """Core-hours of ``cells``, from the finished, uninterrupted cells of every protocol under ``out_root``.

    A variant's seconds per cell are scaled by steps: pretraining and TD3BC steps are weighted by the finished cells'
    mean time per step of each kind (least squares over the finished cells of that variant family; a family with
    none falls back to all cells).

    A variant without finished cells in a protocol with ``seconds_per_step`` (the pixel protocols) is estimated from
    those measured figures instead.

    :return: ``(core-hours, one line saying what it is based on)``
    """
    records = []
    for path in pathlib.Path(out_root).glob("*/*/*/seed*.json"):
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        # a cell resumed in its pretraining before the stages kept their seconds has a wall time shorter than its
        # TD3BC stage: it counted only its last attempt
        complete = record.get("wall_time_s", 0.0) >= record.get("td3bc_wall_time_s", 0.0)
        if "final_normalized_score" in record and not record.get("resumed_at") and record.get("wall_time_s") and complete:
            records.append(record)
    # a protocol's own measured seconds per step stand for its variants until it has finished cells of its own
    measured = {(r.get("protocol"), r["variant"]) for r in records}
    priors = [c for c in cells if c.protocol.seconds_per_step is not None and (c.protocol.name, c.variant) not in measured]
    prior_s = sum(_prior_seconds(c) for c in priors) - _shared_pretraining_seconds(priors)
    basis = f"{len(priors)} cell(s) from the protocol's measured seconds per step" if priors else ""
    if not records:
        if len(priors) == len(cells) and cells:
            return prior_s / 3600.0, basis
        return float("nan"), "no finished cells to estimate from"
    cells = [c for c in cells if c not in priors]
    by_variant: dict[str, list[float]] = {}
    own: dict[tuple[Any, str], list[float]] = {}
    for record in records:
        p = record["settings"]["protocol"]
        steps = p["td3bc_steps"] + (p["pretrain_steps"] if record.get("pretrain_settings") else 0)
        # CPU seconds where recorded: a cell's wall time grows with what else ran on the cores
        seconds = record["cpu_time_s"] if record.get("cpu_time_s") and not record.get("pretrain_resumed_at") else \
            record["wall_time_s"]
        by_variant.setdefault(record["variant"], []).append(seconds / max(steps, 1))
        own.setdefault((record.get("protocol"), record["variant"]), []).append(seconds / max(steps, 1))
    overall = float(sum(sum(v) for v in by_variant.values()) / sum(len(v) for v in by_variant.values()))
    total = 0.0
    for cell in cells:
        # a _norm variant costs what its variant costs, an ablation of SimSR what SimSR costs
        per_step = (own.get((cell.protocol.name, cell.variant)) if cell.protocol.seconds_per_step else None) or \
            by_variant.get(cell.variant) or by_variant.get(cell.variant.removesuffix("_norm"))
        if per_step is None:
            per_step = by_variant.get("simsr_rs") if cell.variant.startswith("simsr") else None
        rate = sum(per_step) / len(per_step) if per_step else overall
        pretrains = VARIANTS[cell.variant].pretrain is not None
        total += rate * (cell.protocol.td3bc_steps + (cell.protocol.pretrain_steps if pretrains else 0))
    basis = "; ".join(b for b in (f"from {len(records)} finished cells (mean seconds per step of each variant)", basis) if b)
    return (total + prior_s) / 3600.0, basis


def _shared_pretraining_seconds(cells: Sequence[Cell]) -> float:
    """The pretraining seconds that :func:`_prior_seconds` counts more than once for cells that share an encoder."""
    groups: dict[tuple, list[Cell]] = {}
    for cell in cells:
        pretrain = VARIANTS[cell.variant].pretrain
        if cell.protocol.share_pretraining and pretrain is not None:
            key = (cell.protocol.name, cell.dataset, cell.seed, json.dumps(pretrain, sort_keys=True))
            groups.setdefault(key, []).append(cell)
    return sum((len(group) - 1) * (group[0].protocol.seconds_per_step or (0.0, 0.0))[0] * group[0].protocol.pretrain_steps
               for group in groups.values())


def _prior_seconds(cell: Cell) -> float:
    """A cell's seconds from its protocol's ``seconds_per_step`` (pretraining, training)."""
    pretrain_s, train_s = cell.protocol.seconds_per_step or (0.0, 0.0)
    pretrains = VARIANTS[cell.variant].pretrain is not None
    return train_s * cell.protocol.td3bc_steps + (pretrain_s * cell.protocol.pretrain_steps if pretrains else 0.0)


def _run_local(cells: list[Cell], workers: int, d3rlpy_python: str | None, niceness: int,
               report: Callable[[dict[str, Any]], None], rerun: bool = False) -> None:
    if workers <= 1 and not niceness:
        for cell in cells:
            report(run_cell(cell, d3rlpy_python, rerun=rerun))
        return
    # a niced sweep runs its cells in worker processes, one worker too: see _worker_init
    context = multiprocessing.get_context("spawn")  # no forked torch state in the workers
    with ProcessPoolExecutor(max_workers=max(workers, 1), mp_context=context, initializer=_worker_init,
                             initargs=(niceness, os.getpid())) as pool:
        futures = [pool.submit(run_cell, cell, d3rlpy_python, True, rerun) for cell in cells]
        for future in as_completed(futures):
            report(future.result())


def lower_priority(niceness: int) -> None:
    """Lower this process's CPU priority by ``niceness``, also where the kernel groups processes by session.

    With Linux's autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``, on by default on desktops
    and on these machines) nice only orders processes within their session's group, and each group gets an equal
    share: a sweep at nice 19 took as much CPU as a nice-0 job started from another shell (measured here: two nice-5
    jobs got 25-31% of a core each beside two nice-19 sweeps, 100% once the sweeps' groups were niced). So the
    process starts a session of its own (a worker is never a group leader, so ``setsid`` succeeds) and nices its
    group too; where either is not possible it keeps the plain nice.
    """
    if not niceness:
        return
    os.nice(niceness)
    try:
        os.setsid()
    except OSError:  # a group leader (the sweep's main process): its group is its shell's; leave it
        return
    try:
        with open("/proc/self/autogroup", "w") as group:
            group.write(str(niceness))
    except OSError:  # no autogroup support (or not Linux): the plain nice is all there is
        pass


def die_with_parent(parent_pid: int) -> None:
    """Linux: have this process sent SIGTERM when the process that started it dies.

    A worker of a niced sweep runs in a session of its own (:func:`lower_priority`), so the sweep's Ctrl-C (sent to
    the terminal's foreground group) or a kill of the sweep did not reach it: it ran its cell on, orphaned. With
    this it stops as the sweep does (the cell resumes from its checkpoint at the next sweep).
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before the call
        os.kill(os.getpid(), signal.SIGTERM)


def _worker_init(niceness: int, parent_pid: int) -> None:
    die_with_parent(parent_pid)
    lower_priority(niceness)
    _single_thread()


def _run_ray(cells: list[Cell], workers: int, d3rlpy_python: str | None, address: str | None,
             report: Callable[[dict[str, Any]], None]) -> None:
    import ray

    # the workers import this file as the module "sweep" and sb3_bisim: every node needs this repository at the same
    # path and sb3-bisim installed; datasets a node lacks are generated there, the cells' files are written here
    pythonpath = os.pathsep.join(p for p in (str(HERE), os.environ.get("PYTHONPATH", "")) if p)
    runtime_env = {"env_vars": {"PYTHONPATH": pythonpath, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}}
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, runtime_env=runtime_env, log_to_driver=False)
        else:  # a local instance sized to the workers asked for
            ray.init(num_cpus=workers, runtime_env=runtime_env, include_dashboard=False, log_to_driver=False,
                     object_store_memory=100 * 1024 * 1024)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_cell)
        pending = {remote.remote(cell, d3rlpy_python, False): cell for cell in cells}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            summary = ray.get(ready[0])
            write_outcome(cell, summary)
            summary.pop("record", None)
            report(summary)
    finally:
        if started_here:
            ray.shutdown()


def _reuse_same_cells(cells: Sequence[Cell], dry_run: bool,
                      say: Callable[..., None]) -> list[tuple[Cell, pathlib.Path]]:
    """Copy each of ``cells`` that another protocol ran with the same settings (:func:`find_same_cell`) unless
    ``dry_run``; return the pairs (cell, source)."""
    same = [(c, src) for c in cells if (src := find_same_cell(c)) is not None]
    for cell, source in same:
        say(f"  {'would reuse' if dry_run else 'reused'} {cell.dataset}/{cell.variant}/seed{cell.seed}: the same cell "
            f"as {source.relative_to(cell.out_root)}")
        if not dry_run:
            reuse_cell(cell, source)
    return same


def _twins(cells: Sequence[Cell]) -> dict[int, Cell]:
    """The cells of one plan whose :func:`cell_signature` equals an earlier cell's of it (``simsr_rs_cr0.01`` after
    ``simsr_rs_tau0.5``), by ``id``, each with that earlier cell: :func:`run_cell` copies them once it has run."""
    first: dict[str, Cell] = {}
    twins: dict[int, Cell] = {}
    for cell in cells:
        key = json.dumps(_signature(cell), sort_keys=True)
        if key in first:
            twins[id(cell)] = first[key]
        else:
            first[key] = cell
    return twins


def _prepare_datasets(protocol: Protocol, datasets: Sequence[str], skip: str | None, say: Callable[..., None],
                      out_root: str | os.PathLike = RESULTS) -> tuple[dict[str, str], dict[str, str]]:
    """The dataset file of each dataset (generated when missing; not looked at when ``skip`` says why), and the
    datasets skipped with the reason. Each state dataset's card (:func:`record_dataset`) is written on the way."""
    paths: dict[str, str] = {}
    skipped: dict[str, str] = {}
    for dataset_id in datasets:
        path, message = (dataset_id, skip) if skip else prepare_dataset(dataset_id, protocol.size_of(dataset_id))
        say(f"dataset {dataset_id}: {message}")
        if path is None:
            skipped[dataset_id] = message
            continue
        paths[dataset_id] = path
        if not skip and dataset_id not in PIXEL_DATASETS:  # a pixel file's summary would load every frame
            say(f"dataset {dataset_id}: {record_dataset(out_root, protocol.name, dataset_id, path)}")
    return paths, skipped


def sweep(protocol: Protocol, datasets: Sequence[str] | None = None, variants: Sequence[str] | None = None,
          seeds: Sequence[int] | None = None, out_root: str | os.PathLike = RESULTS, workers: int = 1,
          backend: str = "local", ray_address: str | None = None, d3rlpy_python: str | None = None,
          dataset_size: int | None = None, force: bool = False, dry_run: bool = False, niceness: int = 0,
          verbose: int = 1, reuse_only: bool = False) -> dict[str, Any]:
    """Run every unfinished cell of a protocol.

    :param protocol: the sizes
    :param datasets: dataset ids or files (default the protocol's)
    :param variants: keys of ``VARIANTS`` (default all)
    :param seeds: seeds (default the protocol's)
    :param out_root: the results root
    :param workers: cells run at once (local processes or Ray tasks), each single-threaded
    :param backend: ``"local"`` (``ProcessPoolExecutor``) or ``"ray"``
    :param ray_address: the Ray cluster to join (default: start a local instance)
    :param d3rlpy_python: the d3rlpy venv's interpreter (default ``benchmarks/.venv-d3rlpy/bin/python``)
    :param dataset_size: transitions per generated dataset (default the protocol's)
    :param force: rerun finished cells too
    :param dry_run: list the cells without running them
    :param niceness: ``os.nice`` increment of local worker processes
    :param verbose: 1 prints the plan and each finished cell
    :param reuse_only: copy the cells another protocol ran with the same settings and run nothing (no dataset is
        generated): e.g. ``representations``' td3bc and simsr_rs_ebs cells from paper12's, while a sweep of the
        protocol's own variants runs beside it
    :return: ``{"ran": [...summaries], "skipped_finished": [...], "skipped_datasets": {...}, "skipped_variants": {...}}``
    """
    say = print if verbose else (lambda *a, **k: None)
    datasets = list(datasets or protocol.datasets)
    chosen = list(variants) if variants else None
    seeds = list(protocol.seeds if seeds is None else seeds)
    unknown = [v for v in chosen or [] if v not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variant(s) {unknown}; valid: {', '.join(VARIANTS)}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend: expected 'local' or 'ray', got {backend!r}")
    if dataset_size is not None:
        protocol = dataclasses.replace(protocol, dataset_size=dataset_size, dataset_sizes=())
    say(protocol.describe())
    say(f"running datasets {datasets}, variants {chosen or 'of the protocol'}, seeds {seeds}")
    skipped_variants: dict[str, str] = {}
    python = pathlib.Path(d3rlpy_python or D3RLPY_PYTHON)
    if not python.exists():
        skipped_variants = {v: f"{python} missing: run benchmarks/setup_d3rlpy.sh"
                            for v in (chosen or protocol.all_variants()) if VARIANTS[v].backend == "d3rlpy"}
    paths, skipped_datasets = _prepare_datasets(protocol, datasets, "dry run" if dry_run else
                                                "reuse only" if reuse_only else None, say, out_root)
    for variant, why in skipped_variants.items():
        say(f"variant {variant}: skipped ({why})")
    cells = [c for c in plan(protocol, datasets, chosen, seeds, paths, out_root) if c.variant not in skipped_variants]
    finished = [] if force else [c for c in cells if is_finished(c.path)]
    todo = [c for c in cells if c not in finished]
    # a cell another protocol already ran with the same settings (e.g. td3bc of paper12 in representations) is copied
    same = [] if force else _reuse_same_cells(todo, dry_run, say)
    todo = [c for c in todo if all(c is not reused for reused, _ in same)]
    say(f"{len(cells)} cells: {len(finished)} finished (skipped), {len(same)} reused from another protocol, "
        f"{len(todo)} to run on {workers} {backend} worker(s)")
    ran: list[dict[str, Any]] = []

    def report(summary: dict[str, Any]) -> None:
        ran.append(summary)
        if summary["status"] == "skipped":
            say(f"[{len(ran)}/{len(todo)}] {summary['cell']}: skipped ({summary['reason']})", flush=True)
        elif summary["status"] == "done":
            say(f"[{len(ran)}/{len(todo)}] {summary['cell']}: final normalised score "
                f"{summary['final_normalized_score']:.1f} ({summary['wall_time_s']:.0f} s)", flush=True)
        else:
            say(f"[{len(ran)}/{len(todo)}] {summary['cell']}: FAILED\n{summary['traceback']}", flush=True)

    if reuse_only:
        say(f"reuse only: {len(todo)} cell(s) not run")
    elif dry_run:
        twins = _twins(todo)
        for cell in todo:
            first = twins.get(id(cell))
            say(f"  would run {cell.dataset}/{cell.variant}/seed{cell.seed} -> {cell.path}" if first is None else
                f"  would copy {cell.dataset}/{cell.variant}/seed{cell.seed} from {first.variant} once that has run "
                "(the same settings)")
        to_run = [c for c in todo if id(c) not in twins]
        hours, basis = estimate_cost(to_run, out_root)
        say(f"estimated cost of the {len(to_run)} cells to run: {hours:.1f} core-hours ({basis}); "
            f"{hours / max(workers, 1):.1f} h on {workers} worker(s)")
    elif todo and backend == "ray":
        _run_ray(todo, workers, None if d3rlpy_python is None else str(python), ray_address, report)
    elif todo:
        _run_local(todo, workers, None if d3rlpy_python is None else str(python), niceness, report, force)
    return {"ran": ran, "skipped_finished": [str(c.path) for c in finished], "skipped_datasets": skipped_datasets,
            "skipped_variants": skipped_variants, "reused": {str(c.path): str(src) for c, src in same}}


def _csv(text: str | None) -> list[str] | None:
    return [t.strip() for t in text.split(",") if t.strip()] if text else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", choices=sorted(PROTOCOLS), default="mini")
    parser.add_argument("--tiny", action="store_true", help="the tiny protocol (tests): a few hundred steps")
    parser.add_argument("--datasets", default=None, help="comma-separated dataset ids or files (default the protocol's)")
    parser.add_argument("--variants", default=None, help=f"comma-separated, of {','.join(VARIANTS)} (default all)")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds (default the protocol's)")
    parser.add_argument("--dataset-size", type=int, default=None, help="transitions per generated dataset")
    parser.add_argument("--out", default=str(RESULTS), help="results root")
    parser.add_argument("--workers", type=int, default=1, help="cells at once, each single-threaded")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--ray-address", default=None, help="join this Ray cluster (e.g. auto) instead of a local one")
    parser.add_argument("--d3rlpy-python", default=None, help="the d3rlpy venv's python")
    parser.add_argument("--nice", type=int, default=0, help="niceness increment of local worker processes")
    parser.add_argument("--force", action="store_true", help="rerun finished cells")
    parser.add_argument("--dry-run", action="store_true", help="list the cells, run nothing")
    parser.add_argument("--reuse-only", action="store_true",
                        help="copy the cells other protocols ran with the same settings, run nothing")
    args = parser.parse_args(argv)
    protocol = PROTOCOLS["tiny" if args.tiny else args.protocol]
    seeds = [int(s) for s in _csv(args.seeds)] if args.seeds else None
    outcome = sweep(protocol, _csv(args.datasets), _csv(args.variants), seeds, args.out, args.workers, args.backend,
                    args.ray_address, args.d3rlpy_python, args.dataset_size, args.force, args.dry_run, args.nice,
                    reuse_only=args.reuse_only)
    failed = [s for s in outcome["ran"] if s["status"] == "failed"]
    skipped = [s for s in outcome["ran"] if s["status"] == "skipped"]
    print(f"done: {len(outcome['ran']) - len(failed) - len(skipped)} ran, {len(failed)} failed, "
          f"{len(skipped)} taken by another process, "
          f"{len(outcome['skipped_finished'])} already finished, datasets skipped: {list(outcome['skipped_datasets'])}, "
          f"variants skipped: {list(outcome['skipped_variants'])}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
