"""One experiment pipeline: pretrain an encoder, train TD3BC, evaluate, checkpoint, resume exactly, save.

:func:`run_pretrain` and :func:`run_train` own a run folder; the command line (``sb3-bisim pretrain`` / ``train``), the
demo and the sweep call them and keep only their own argument parsing. A run folder holds:

- ``run.json``: the run's configuration (a rerun with other settings is refused while a checkpoint is there);
- SB3's ``progress.csv`` and tensorboard files;
- ``checkpoint.pt`` (pretraining) or ``checkpoint.zip`` (TD3BC) while the run is unfinished;
- the result: ``encoder.pt`` and ``diagnostics.json``, or ``model.zip`` and ``result.json``.

A folder holding a finished run, or any file of the other kind of run, is refused without ``force``. Finishing is
one step that a rerun can complete: the run writes a final checkpoint (after the final evaluation), then its result
files, and removes the checkpoint last; result files beside a checkpoint mean a run killed while finishing, which
the rerun resumes from that checkpoint and finishes, with the same result. ``force`` removes the other kind's
files, keeps (resumes) a readable checkpoint of the same settings, and otherwise removes the old result before the
checkpoints and before the new ``run.json`` is written: a forced rerun that fails leaves no result, never the old
result beside the new settings.

Rerunning an interrupted run (even one killed with SIGKILL) resumes from its last checkpoint, and on CPU it ends
with bit-identical parameters to an uninterrupted run with the same seed: a checkpoint holds the weights, the
optimisers, the step counter, the RNG states of torch, numpy and Python, the logger's running means and the
histories of the evaluation and diagnostic callbacks. ``run_train`` with ``pretrain`` runs the pretraining as a
first stage in ``<out>/pretrain`` (resumable in the same way), then TD3BC on the frozen encoder.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import pathlib
import random
import shutil
import time
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from sb3_bisim.bisim.pixel_pretrain import PixelBisimPretrainer
from sb3_bisim.bisim.pretrain import BisimPretrainer
from sb3_bisim.callbacks import BisimResidualCallback, EffectiveDimensionCallback, NormalizedScoreEvalCallback
from sb3_bisim.checks import check_finite_tensors, check_number, parse_json
from sb3_bisim.data import OfflineDataset, as_dataset, load_dataset
from sb3_bisim.data.image_dataset import ImageDataset
from sb3_bisim.data.pixels import make_pixel_env
from sb3_bisim.drqbc import DrQBC
from sb3_bisim.errors import ModelFileError, OutputExistsError, SB3BisimError
from sb3_bisim.extractors import BisimEncoder, read_encoder_file
from sb3_bisim.pixel_extractors import PixelBisimEncoder
from sb3_bisim.td3bc import TD3BC
from sb3_bisim.utils import available_memory, format_bytes, make_logger, write_file_atomically, write_json_atomically

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

#: the archive member of ``checkpoint.zip`` that holds what SB3's zip does not (RNG states, callback histories)
RESUME_MEMBER = "sb3_bisim_resume.json"
_RESUME_FORMAT = "sb3_bisim.resume"
#: values of ``TrainConfig.algo``: TD3BC on states, DrQ+BC (:class:`~sb3_bisim.drqbc.DrQBC`) on image datasets
ALGOS = ("td3bc", "drqbc")
#: fields added after run folders existed: left out of ``run.json`` at their defaults, so that those folders still
#: resume (a run with other settings is refused)
_LATER_FIELDS: dict[str, Any] = {"algo": "td3bc", "frame_stack": 3}


class RunFolderError(SB3BisimError, ValueError):
    """A run folder that cannot be used as asked (busy, other settings, a file where a folder should be)."""


# ----------------------------------------------------------------------------- configurations
@dataclasses.dataclass
class PretrainConfig:
    """A pretraining run.

    :param dataset: a dataset id, file or folder (what ``load_dataset`` takes)
    :param objective: keyword arguments of :class:`~sb3_bisim.bisim.BisimPretrainer` (``objective``, ``expectile``,
        ``reward_scaling``, ``reward_scale``, ``gamma``, ``batch_size``, ``learning_rate``, ``target_update``,
        ``terminal_mask``...); what is left out takes the pretrainer's default for the objective
    :param steps: gradient steps
    :param seed: seed of the initial weights and of the batches
    :param diagnostics_every: effective dimension and bisimulation residual every this many steps (0: off)
    :param log_interval: ``bisim/loss`` every this many steps
    :param checkpoint_freq: steps between checkpoints (0: none)
    :param device: ``"cpu"``, ``"cuda"``... or ``"auto"``
    :param frame_stack: for an image dataset, the frames stacked per observation (ignored for states); an image
        dataset pretrains a :class:`~sb3_bisim.pixel_extractors.PixelBisimEncoder`
        (:class:`~sb3_bisim.bisim.pixel_pretrain.PixelBisimPretrainer`, on random-shifted stacks)
    """

    dataset: str
    objective: dict[str, Any] = dataclasses.field(default_factory=dict)
    steps: int = 100_000
    seed: int = 0
    diagnostics_every: int = 1000
    log_interval: int = 1000
    checkpoint_freq: int = 10_000
    device: str = "auto"
    frame_stack: int = 3

    def __post_init__(self) -> None:
        _check_positive("steps", self.steps)
        _check_positive("frame_stack", self.frame_stack)
        _check_positive("log_interval", self.log_interval)
        _check_non_negative("checkpoint_freq", self.checkpoint_freq)
        _check_non_negative("diagnostics_every", self.diagnostics_every)


@dataclasses.dataclass
class TrainConfig:
    """A TD3BC run, on raw states, on a given encoder file, or on an encoder pretrained first.

    :param dataset: a dataset id, file or folder (what ``load_dataset`` takes)
    :param env_id: the env to evaluate in (None: the dataset's)
    :param steps: TD3BC gradient steps
    :param encoder: a ``BisimEncoder.save`` file to train on, frozen (copied to ``<out>/encoder.pt``)
    :param pretrain: pretrain an encoder first: keyword arguments of the pretrainer, plus ``steps`` (default 100k)
        and ``diagnostics_every`` (default 1000)
    :param td3bc: keyword arguments of :class:`~sb3_bisim.TD3BC` (``batch_size``, ``alpha``, ``reward_scaling``...)
    :param seed: seed of TD3BC (and of the pretraining)
    :param eval_freq: evaluate every this many steps (0: only at the end; -1: never)
    :param eval_episodes: episodes per evaluation
    :param final_eval_episodes: episodes of the final evaluation (None: ``eval_episodes``)
    :param log_interval: ``train/*`` every this many steps
    :param checkpoint_freq: steps between checkpoints (0: none); a multiple of ``eval_freq`` keeps the evaluations'
        schedule on resume
    :param device: ``"cpu"``, ``"cuda"``... or ``"auto"``
    :param algo: ``"td3bc"`` (states) or ``"drqbc"`` (image datasets: :class:`~sb3_bisim.drqbc.DrQBC`, ``td3bc``
        holding its keyword arguments, evaluated in :func:`~sb3_bisim.data.pixels.make_pixel_env` with the dataset's
        image size, lighting and frame stack)
    :param frame_stack: for an image dataset, the frames stacked per observation (ignored for states)
    """

    dataset: str
    env_id: str | None = None
    steps: int = 1_000_000
    encoder: str | None = None
    pretrain: dict[str, Any] | None = None
    td3bc: dict[str, Any] = dataclasses.field(default_factory=dict)
    seed: int = 0
    eval_freq: int = 5000
    eval_episodes: int = 10
    final_eval_episodes: int | None = None
    log_interval: int = 1000
    checkpoint_freq: int = 50_000
    device: str = "auto"
    algo: str = "td3bc"
    frame_stack: int = 3

    def __post_init__(self) -> None:
        _check_positive("steps", self.steps)
        _check_positive("eval_episodes", self.eval_episodes)
        _check_positive("frame_stack", self.frame_stack)
        if self.algo not in ALGOS:
            raise ValueError(f"algo: expected one of {', '.join(ALGOS)}, got {self.algo!r}")
        _check_positive("log_interval", self.log_interval)
        _check_non_negative("checkpoint_freq", self.checkpoint_freq)
        if self.eval_freq < -1:
            raise ValueError("eval_freq: expected -1 (never), 0 (only at the end) or a positive integer, "
                             f"got {self.eval_freq}")
        if self.final_eval_episodes is not None:
            _check_positive("final_eval_episodes", self.final_eval_episodes)
        if self.encoder is not None and self.pretrain is not None:
            raise ValueError("encoder and pretrain: expected at most one of them (a file, or an encoder to pretrain)")

    def pretrain_config(self) -> PretrainConfig | None:
        """The first stage's configuration, when the run pretrains an encoder."""
        if self.pretrain is None:
            return None
        objective = dict(self.pretrain)
        steps = int(objective.pop("steps", 100_000))
        every = int(objective.pop("diagnostics_every", 1000))
        # bisim/loss at least as often as the diagnostics, so that the csv has a row for each of them
        log_interval = min(self.log_interval, every or steps, steps)
        return PretrainConfig(self.dataset, objective, steps=steps, seed=self.seed, diagnostics_every=every,
                              log_interval=log_interval, checkpoint_freq=self.checkpoint_freq and
                              min(self.checkpoint_freq, steps), device=self.device, frame_stack=self.frame_stack)


def _check_positive(name: str, value: int) -> None:
    if not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")


def _check_non_negative(name: str, value: int) -> None:
    if not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name}: expected 0 (off) or a positive integer, got {value!r}")


def _check_batch_fits(batch_size: Any, dataset: OfflineDataset, name: str, pairs: bool = False) -> None:
    """Refuse, before any folder is made, a batch whose arrays (and, for a pretraining objective, its batch x batch
    distances) do not fit in the memory available now: ``--batch-size 2**40`` is one line, not a failed allocation."""
    if not isinstance(batch_size, int) or isinstance(batch_size, bool):
        return  # a bad type is named by the learner's own check
    row = 4 * (2 * math.prod(dataset.observation_space.shape) + math.prod(dataset.action_space.shape) + 3)
    need = batch_size * row + (4 * batch_size * batch_size if pairs else 0)
    available = available_memory()
    if available is not None and need > available:
        raise ValueError(f"{name}: expected a batch that fits in memory ({format_bytes(available)} available), got "
                         f"{batch_size} rows ({format_bytes(need)})")


def _jsonable(payload: Any) -> Any:
    return json.loads(json.dumps(payload, default=str))


def _settings(config: Any) -> dict[str, Any]:
    """A configuration as ``run.json`` holds it (:data:`_LATER_FIELDS` at their defaults left out)."""
    settings = _jsonable(dataclasses.asdict(config))
    for key, default in _LATER_FIELDS.items():
        if key in settings and settings[key] == default:
            del settings[key]
    return settings


# ----------------------------------------------------------------------------- results
@dataclasses.dataclass
class PretrainResult:
    """What :func:`run_pretrain` returns.

    :param encoder: the trained encoder (trainable; ``BisimEncoder(space, pretrained=encoder_path)`` loads it frozen)
    :param encoder_path: ``<out>/encoder.pt``
    :param diagnostics: the effective-dimension and residual curves, ``{name: {"steps": [...], "values": [...]}}``
    :param resumed_at: the steps this run was resumed at (empty for an uninterrupted run)
    :param wall_time_s: seconds spent in this and earlier (interrupted) attempts of the pretraining
    """

    encoder: BisimEncoder
    encoder_path: pathlib.Path
    diagnostics: dict[str, dict[str, list]]
    resumed_at: list[int]
    wall_time_s: float = 0.0


@dataclasses.dataclass
class TrainResult:
    """What :func:`run_train` returns.

    :param model: the trained model
    :param model_path: ``<out>/model.zip``
    :param evaluations: ``{"steps", "normalized_scores", "mean_returns"}`` of every evaluation, the final one last
    :param diagnostics: the pretraining's curves (empty without pretraining)
    :param resumed_at: the steps this run (its TD3BC stage) was resumed at
    :param wall_time_s: seconds spent in this and earlier (interrupted) attempts of the TD3BC stage
    :param pretrain_wall_time_s: the same for the pretraining stage (None without one, or when its run folder
        predates this record)
    :param pretrain_resumed_at: the steps the pretraining stage was resumed at
    """

    model: TD3BC
    model_path: pathlib.Path
    evaluations: dict[str, list]
    diagnostics: dict[str, dict[str, list]]
    resumed_at: list[int]
    wall_time_s: float
    pretrain_wall_time_s: float | None = None
    pretrain_resumed_at: list[int] = dataclasses.field(default_factory=list)

    @property
    def final_normalized_score(self) -> float | None:
        scores = self.evaluations["normalized_scores"]
        return float(scores[-1]) if scores else None


# ----------------------------------------------------------------------------- run folders
@dataclasses.dataclass(frozen=True)
class _RunKind:
    """The files one kind of run writes in its folder.

    :param name: ``"pretrain"`` or ``"train"``
    :param results: the files of the finished run, written after its final checkpoint
    :param checkpoints: the files a rerun resumes from; the first is the run's own checkpoint, which is also written
        at the end (the final checkpoint, before the results) and removed last: results beside it mean a run killed
        while finishing, which a rerun completes from it
    :param also: other files of the run (the pretraining's diagnostics, the copy of a train run's encoder)
    :param key: a ``run.json`` key of this kind's settings only
    """

    name: str
    results: tuple[str, ...]
    checkpoints: tuple[str, ...]
    also: tuple[str, ...]
    key: str

    @property
    def files(self) -> tuple[str, ...]:
        return (*self.results, *self.checkpoints, *self.also)


_PRETRAIN = _RunKind("pretrain", ("encoder.pt",), ("checkpoint.pt",), ("diagnostics.json",), "objective")
# a run killed while pretraining, or between the stages, resumes too
_TRAIN = _RunKind("train", ("model.zip", "result.json"), ("checkpoint.zip", "pretrain/checkpoint.pt",
                                                          "pretrain/encoder.pt"), ("encoder.pt",), "td3bc")
_KINDS = (_PRETRAIN, _TRAIN)


@contextlib.contextmanager
def _run_folder(out: str | os.PathLike, kind: _RunKind, config: Any, force: bool) -> Iterator[tuple[pathlib.Path, bool]]:
    """Claim the run folder ``out`` for a run of ``kind``; yield ``(folder, resume)``.

    Without ``force``: ``OutputExistsError`` when it holds a finished run of this kind or any file of another kind's
    run; ``RunFolderError`` when a checkpoint of a run with other settings is there. With ``force``, another kind's
    files go, and a checkpoint is kept (resumed) only when it is readable and of these settings; otherwise the old
    result goes first, then the checkpoints, and only then is the new ``run.json`` written, so that a forced rerun
    that fails leaves no old result beside the new settings. ``RunFolderError`` too when another process runs there.
    """
    folder = pathlib.Path(out)
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(f"{folder}: exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    with _exclusive(folder):
        # SB3's csv logger opens progress.csv in place: a link there would truncate the file it points to
        if (folder / "progress.csv").is_symlink():
            raise RunFolderError(f"{folder / 'progress.csv'}: is a symbolic link, which the run would write through "
                                 f"(to '{os.readlink(folder / 'progress.csv')}'); remove it")
        settings = _settings(config)
        _claim(folder, kind, settings, force)
        resume = bool(_present(folder, kind.checkpoints))
        if resume:
            if _read_json(folder / "run.json") != settings:
                raise RunFolderError(f"{folder}: holds a checkpoint of an interrupted run with other settings; rerun "
                                     "that run to resume it, or pass --force (force=True) to start over")
        else:
            write_json_atomically(folder / "run.json", settings)
        yield folder, resume


def _present(folder: pathlib.Path, names: Sequence[str]) -> list[str]:
    return [name for name in names if (folder / name).exists()]


def _claim(folder: pathlib.Path, kind: _RunKind, settings: dict[str, Any], force: bool) -> None:
    """Refuse (without ``force``) or remove (with it) what ``folder`` holds that a run of ``kind`` would replace."""
    other, foreign = _foreign_files(folder, kind)
    finished = [] if _present(folder, kind.checkpoints[:1]) else _present(folder, kind.results)
    if not force:
        if foreign:
            raise OutputExistsError(f"{folder}: holds {', '.join(foreign)} of a {other} run; pass --force (force=True) "
                                    "to replace them, or choose another output folder")
        if finished:
            raise OutputExistsError(f"{folder}: already holds {', '.join(finished)} (a finished {kind.name} run); pass "
                                    "--force (force=True) to replace it, or choose another output folder")
        return
    _unlink(folder, foreign)
    if not _resumable(folder, kind, settings):
        # the result first: a kill before the checkpoints go leaves the old run's checkpoint beside its run.json
        _unlink(folder, [*kind.results[::-1], *kind.also, *kind.checkpoints])


def _foreign_files(folder: pathlib.Path, kind: _RunKind) -> tuple[str | None, list[str]]:
    """The kind of the other run whose files are in ``folder`` and those files (``(None, [])`` when none are): all of
    its files when ``run.json`` is that kind's, else those this kind never writes."""
    settings = _read_json(folder / "run.json")
    for other in _KINDS:
        if other is not kind:
            theirs = isinstance(settings, dict) and other.key in settings
            names = _present(folder, [name for name in other.files if theirs or name not in kind.files])
            if names:
                return other.name, names
    return None, []


def _resumable(folder: pathlib.Path, kind: _RunKind, settings: dict[str, Any]) -> bool:
    """Whether ``folder`` holds checkpoints of a run with ``settings``, all readable: ``force`` keeps them (the
    resumed run ends as a new one would, so throwing them away would only cost time)."""
    present = _present(folder, kind.checkpoints)
    return bool(present) and _read_json(folder / "run.json") == settings and all(
        _readable_checkpoint(folder / name) for name in present)


def _readable_checkpoint(path: pathlib.Path) -> bool:
    """Whether a checkpoint (``.zip``: ``run_train``'s; ``.pt``: a torch file) can be read back."""
    try:
        if path.suffix == ".zip":
            read_resume_state(path)
        else:
            th.load(path, map_location="cpu", weights_only=True)
    except Exception:  # any failure means: not resumable, start over
        return False
    return True


def _unlink(folder: pathlib.Path, names: Sequence[str]) -> None:
    for name in names:
        (folder / name).unlink(missing_ok=True)


@contextlib.contextmanager
def _exclusive(folder: pathlib.Path) -> Iterator[None]:
    """A non-blocking lock on ``folder/.run.lock``: two runs in one folder would overwrite each other's files."""
    # never through a link (O_NOFOLLOW: a link there is an OSError), which would create the file it points to
    fd = os.open(folder / ".run.lock", os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunFolderError(f"{folder}: another run is using this folder now") from None
        yield
    finally:
        os.close(fd)  # closing releases the lock


def _read_json(path: pathlib.Path) -> Any:
    try:
        return parse_json(path.read_bytes(), str(path))  # nested too deep: a ValueError, not a RecursionError
    except (OSError, ValueError):
        return None


def _read_csv(path: pathlib.Path) -> list[dict[str, str]]:
    try:
        return list(csv.DictReader(path.read_text().splitlines()))
    except OSError:
        return []


def _replay_csv(logger: Logger, rows: list[dict[str, str]], step: int, step_key: str) -> None:
    """Write the rows of an interrupted run's ``progress.csv`` up to ``step`` into the new csv (not tensorboard)."""
    last = 0
    for row in rows:
        value = row.get(step_key) or ""
        if value and float(value) > step:
            break
        last = int(float(value)) if value else last  # a row without the step (the diagnostics' start) keeps the last
        for key, text in row.items():
            if key and text not in (None, ""):
                logger.record(key, float(text), exclude=("stdout", "log", "json", "tensorboard"))
        logger.dump(last)


# ----------------------------------------------------------------------------- resumable state
def rng_state() -> dict[str, Any]:
    """The RNG states of Python, numpy and torch (CPU, and CUDA when initialised) as JSON values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss = random.getstate()
    state: dict[str, Any] = {"python": [version, list(internal), gauss],
                             "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)],
                             "torch": th.get_rng_state().tolist()}
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = [s.tolist() for s in th.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    th.set_rng_state(th.tensor(state["torch"], dtype=th.uint8))
    if "cuda" in state and th.cuda.is_available():
        th.cuda.set_rng_state_all([th.tensor(s, dtype=th.uint8) for s in state["cuda"]])


#: the attributes in which each callback keeps its history (lists of ``(step, value)``, or parallel lists for the
#: evaluation, whose steps are ``timesteps``)
_HISTORY_KEYS: dict[type, tuple[str, ...]] = {
    NormalizedScoreEvalCallback: ("timesteps", "mean_rewards", "normalized_scores"),
    EffectiveDimensionCallback: ("effective_dims", "effective_dims_eig", "feature_norms"),
    BisimResidualCallback: ("residual_means", "residual_abs", "residual_positive_fracs"),
}


#: the history attributes that hold ``(step, value)`` pairs
_PAIR_KEYS = frozenset(k for cls, keys in _HISTORY_KEYS.items() if cls is not NormalizedScoreEvalCallback for k in keys)


def _history_keys(callback: BaseCallback) -> tuple[str, ...]:
    return next((keys for cls, keys in _HISTORY_KEYS.items() if isinstance(callback, cls)), ())


def _histories(callbacks: Sequence[BaseCallback]) -> dict[str, dict[str, list]]:
    """The histories of the callbacks that keep one, by class name."""
    return {type(cb).__name__: {k: [list(v) if isinstance(v, tuple) else v for v in getattr(cb, k)]
                                for k in _history_keys(cb)}
            for cb in callbacks if _history_keys(cb)}


def _restore_histories(callbacks: Sequence[BaseCallback], saved: dict[str, dict[str, list]], before: int) -> None:
    """Put back the saved histories, keeping the entries of steps below ``before`` (later ones are recomputed)."""
    for cb in callbacks:
        keys = _history_keys(cb)
        values = {k: [tuple(v) if isinstance(v, list) else v for v in saved.get(type(cb).__name__, {}).get(k, [])]
                  for k in keys}
        if isinstance(cb, NormalizedScoreEvalCallback):
            keep = [i for i, step in enumerate(values["timesteps"]) if step < before]
            for k in keys:
                setattr(cb, k, [values[k][i] for i in keep if i < len(values[k])])
        else:
            for k in keys:
                setattr(cb, k, [entry for entry in values[k] if entry[0] < before])


def _drop_off_schedule(callbacks: Sequence[BaseCallback], steps: Sequence[int]) -> None:
    """Remove the values a diagnostic computed at a resume step that is not on its schedule (an uninterrupted run
    has none there)."""
    for cb in callbacks:
        every = getattr(cb, "every", None)
        for step in steps:
            if every and step % every and not isinstance(cb, NormalizedScoreEvalCallback):
                for k in _history_keys(cb):
                    setattr(cb, k, [entry for entry in getattr(cb, k) if entry[0] != step])


class _TimedCallback(BaseCallback):
    """A callback that keeps a stage's wall seconds across resumes: ``wall_time_s`` of the earlier (interrupted)
    attempts plus the time since this one started."""

    def __init__(self, wall_time_s: float = 0.0):
        super().__init__()
        self.wall_time_s = wall_time_s
        self._start = time.perf_counter()

    def elapsed(self) -> float:
        """Seconds of the stage so far, earlier attempts included."""
        return self.wall_time_s + time.perf_counter() - self._start


class _TrainCheckpoint(_TimedCallback):
    """Saves ``checkpoint.zip`` every ``every`` gradient steps: SB3's zip plus :data:`RESUME_MEMBER`.

    SB3 calls back after counting step t and before its gradient step, so t - 1 steps are done; the checkpoint
    stores that count. On resume, :meth:`_on_training_start` (after SB3's ``_setup_learn``, which re-seeds) puts back
    the RNG states and the logger's running means saved with the checkpoint.
    """

    def __init__(self, path: pathlib.Path, every: int, callbacks: Sequence[BaseCallback], wall_time_s: float = 0.0,
                 resume_state: dict[str, Any] | None = None):
        super().__init__(wall_time_s)
        self.path, self.every, self.callbacks = path, every, callbacks
        self.resume_state = resume_state

    def _on_training_start(self) -> None:
        self._start = time.perf_counter()
        if self.resume_state is not None:
            try:
                set_rng_state(self.resume_state["rng"])
            except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as error:
                raise ModelFileError(f"{self.path}: member {RESUME_MEMBER}: field 'rng': not the RNG states a "
                                     f"checkpoint holds ({type(error).__name__}); pass --force to start over") from None
            self.model.set_sampler_state(self.resume_state.get("sampler"))  # the device-sampling generator's
            saved = self.resume_state["logger"]
            self.logger.name_to_value.update(saved["values"])
            self.logger.name_to_count.update(saved["counts"])
            # SB3's dump zips the values with their excluded outputs: every restored value needs an entry
            excluded = saved.get("excluded", {})
            for key in saved["values"]:
                self.logger.name_to_excluded.setdefault(key, tuple(excluded.get(key, ())))

    def _on_step(self) -> bool:
        done = self.model.num_timesteps - 1
        if self.every and done > 0 and done % self.every == 0:
            self.save(done)
        return True

    def save(self, done: int, evaluated: bool = False) -> None:
        """Write the checkpoint of ``done`` gradient steps.

        :param done: the steps done (the model's counter is set to it while saving, then put back)
        :param evaluated: the final checkpoint, after the final evaluation (kept in the histories): a rerun from it
            only writes the result's files
        """
        self.model.check_finite()  # never a checkpoint of diverged weights: the last good one stays
        state = {"format": _RESUME_FORMAT, "version": 1, "num_timesteps": done, "rng": rng_state(),
                 "sampler": self.model.sampler_state(),
                 "logger": {"values": dict(self.logger.name_to_value), "counts": dict(self.logger.name_to_count),
                            "excluded": {k: list(v or ()) for k, v in self.logger.name_to_excluded.items()}},
                 "callbacks": _histories(self.callbacks), "wall_time_s": self.elapsed(),
                 "resumed_at": list((self.resume_state or {}).get("resumed_at", [])), "evaluated": evaluated}
        model = self.model
        counter, model.num_timesteps = model.num_timesteps, done  # so that the resumed run counts on from here

        def write(tmp: pathlib.Path) -> None:
            with open(tmp, "wb") as file:  # a file object: SB3 adds no ".zip"
                model.save(file)
            with zipfile.ZipFile(tmp, "a") as archive:
                archive.writestr(RESUME_MEMBER, json.dumps(_jsonable(state)))

        try:
            write_file_atomically(self.path, write)
        finally:
            model.num_timesteps = counter


def read_resume_state(path: pathlib.Path) -> dict[str, Any]:
    """The :data:`RESUME_MEMBER` of a ``checkpoint.zip`` (``ModelFileError`` naming the file when it is not one)."""
    try:
        with zipfile.ZipFile(path) as archive:
            state = parse_json(archive.read(RESUME_MEMBER), f"{path}: member {RESUME_MEMBER}")
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as error:
        raise ModelFileError(f"{path}: not a checkpoint of `run_train` ({type(error).__name__}: {error}); pass --force "
                             "(force=True) to start over") from error
    if not isinstance(state, dict) or state.get("format") != _RESUME_FORMAT:
        raise ModelFileError(f"{path}: member {RESUME_MEMBER}: expected format {_RESUME_FORMAT!r}; pass --force to start over")
    try:
        _check_resume_state(state, f"{path}: member {RESUME_MEMBER}")
    except ValueError as error:
        raise ModelFileError(f"{error}; pass --force to start over") from None
    return state


def _check_resume_state(state: dict[str, Any], where: str) -> None:
    """Each field of a checkpoint's resume state has its type and range (``ValueError`` naming the field)."""
    check_number(f"{where}: field 'num_timesteps'", state.get("num_timesteps"), low=0, integer=True)
    check_number(f"{where}: field 'wall_time_s'", state.get("wall_time_s", 0.0), low=0.0)
    resumed = state.get("resumed_at", [])
    if not isinstance(resumed, list):
        raise ValueError(f"{where}: field 'resumed_at': expected a list of steps, got {type(resumed).__name__}")
    for step in resumed:
        check_number(f"{where}: field 'resumed_at'", step, low=0, integer=True)
    for key in ("rng", "callbacks", "logger"):
        if not isinstance(state.get(key), dict):
            raise ValueError(f"{where}: field '{key}': expected a JSON object, got {type(state.get(key)).__name__}")
    logger = state["logger"]
    if not all(isinstance(logger.get(key), dict) for key in ("values", "counts")):
        raise ValueError(f"{where}: field 'logger': expected objects 'values' and 'counts'")
    for key, value in logger["values"].items():
        check_number(f"{where}: field 'logger', value {key[:60]!r}", value)
    for key, value in logger["counts"].items():
        check_number(f"{where}: field 'logger', count {key[:60]!r}", value, low=0, integer=True)
    excluded = logger.get("excluded", {})
    if not isinstance(excluded, dict) or not all(
            isinstance(v, list) and all(isinstance(name, str) for name in v) for v in excluded.values()):
        raise ValueError(f"{where}: field 'logger': expected 'excluded' to map keys to lists of output names")
    _check_histories(state["callbacks"], where)
    if not isinstance(state.get("evaluated", False), bool):
        raise ValueError(f"{where}: field 'evaluated': expected true or false")


def _check_histories(saved: Any, where: str) -> None:
    """Saved callback histories, ``{callback: {key: [value or [step, value], ...]}}``, each value a finite number
    (``ValueError`` naming the entry)."""
    if not isinstance(saved, dict):
        raise ValueError(f"{where}: field 'callbacks': expected a JSON object, got {type(saved).__name__}")
    for name, histories in saved.items():
        field = f"{where}: field 'callbacks', entry {name[:60]!r}"
        if not isinstance(histories, dict):
            raise ValueError(f"{field}: expected a JSON object, got {type(histories).__name__}")
        for key, values in histories.items():
            if not isinstance(values, list):
                raise ValueError(f"{field}, key {key[:60]!r}: expected a list, got {type(values).__name__}")
            pairs = key in _PAIR_KEYS  # the diagnostics' histories hold (step, value) pairs, the evaluation's values
            for value in values:
                if pairs:
                    if not (isinstance(value, list) and len(value) == 2):
                        raise ValueError(f"{field}, key {key[:60]!r}: expected [step, value] pairs, got {value!r:.40}")
                    check_number(f"{field}, key {key[:60]!r}: step", value[0], low=0, integer=True)
                    value = value[1]
                check_number(f"{field}, key {key[:60]!r}", value)


class _PretrainCheckpoint(_TimedCallback):
    """Saves the pretrainer's checkpoint every ``every`` steps, after the diagnostics of that step.

    The diagnostics' histories go to ``diagnostics.json`` first, then the checkpoint: a kill between the two leaves
    histories newer than the checkpoint, which the resume truncates.
    """

    def __init__(self, trainer: BisimPretrainer, path: pathlib.Path, sidecar: pathlib.Path, every: int,
                 callbacks: Sequence[BaseCallback], total: int, wall_time_s: float = 0.0,
                 resumed_at: Sequence[int] = ()):
        super().__init__(wall_time_s)
        self.trainer, self.path, self.sidecar, self.every = trainer, path, sidecar, every
        self.callbacks, self.total, self.resumed_at = callbacks, total, list(resumed_at)

    def _on_step(self) -> bool:
        step = self.trainer.num_timesteps
        if self.every and step % self.every == 0 and step < self.total:
            self.save()
        return True

    def save(self) -> None:
        """Write the histories (with the steps resumed at), then the checkpoint; at the end too (the final one)."""
        write_json_atomically(self.sidecar, {"steps": self.trainer.num_timesteps, "callbacks": _histories(self.callbacks),
                                             "wall_time_s": self.elapsed(), "resumed_at": self.resumed_at})
        self.trainer.save_checkpoint(self.path)


def _curve(pairs: Sequence[tuple[int, float]]) -> dict[str, list]:
    return {"steps": [int(s) for s, _ in pairs], "values": [float(v) for _, v in pairs]}


def diagnostic_curves(callbacks: Sequence[BaseCallback]) -> dict[str, dict[str, list]]:
    """The curves of :class:`EffectiveDimensionCallback` and :class:`BisimResidualCallback` among ``callbacks``."""
    curves: dict[str, dict[str, list]] = {}
    for cb in callbacks:
        if isinstance(cb, EffectiveDimensionCallback):
            curves.update(effective_dim=_curve(cb.effective_dims), effective_dim_eig=_curve(cb.effective_dims_eig),
                          feature_norm=_curve(cb.feature_norms))
        elif isinstance(cb, BisimResidualCallback):
            curves.update(residual_mean=_curve(cb.residual_means), residual_abs=_curve(cb.residual_abs),
                          residual_positive_frac=_curve(cb.residual_positive_fracs))
    return curves


# ----------------------------------------------------------------------------- pretraining
def run_pretrain(config: PretrainConfig, out: str | os.PathLike, *, dataset: OfflineDataset | None = None,
                 force: bool = False, progress_bar: bool = False, verbose: int = 0,
                 callback: Sequence[BaseCallback] = ()) -> PretrainResult:
    """Pretrain an encoder in the run folder ``out`` (resuming from its checkpoint), and save ``encoder.pt``.

    :param config: the run's settings
    :param out: the run folder
    :param dataset: the dataset, when already loaded (else ``config.dataset`` is loaded)
    :param force: replace a finished run's ``encoder.pt`` (or another kind of run's files) / start over from a
        checkpoint of other settings (one of these settings is resumed)
    :param progress_bar: show a progress bar
    :param verbose: 1 prints the logs
    :param callback: more callbacks (after the diagnostics)
    :return: the encoder, its file and the diagnostics' curves
    """
    # bad input fails before any folder
    dataset = as_dataset(dataset) if dataset is not None else load_dataset(config.dataset, frame_stack=config.frame_stack)
    # an image dataset: the convolutional encoder, on random-shifted frame stacks; built before the folder, so that
    # settings the objective refuses fail before any file is written
    pretrainer = PixelBisimPretrainer if isinstance(dataset, ImageDataset) else BisimPretrainer
    _check_batch_fits(config.objective.get("batch_size", 256), dataset, "pretraining: batch_size", pairs=True)
    trainer = pretrainer(dataset, seed=config.seed, device=config.device, verbose=verbose, **config.objective)
    with _run_folder(out, _PRETRAIN, config, force) as (folder, resume):
        checkpoint, sidecar = folder / "checkpoint.pt", folder / "diagnostics.json"
        old_rows = _read_csv(folder / "progress.csv") if resume else []  # read before the logger truncates it
        trainer.logger = logger = make_logger(folder, verbose)
        diagnostics = _pretrain_diagnostics(trainer, config.diagnostics_every)
        saved = _resume_pretrain(trainer, diagnostics, checkpoint, sidecar, old_rows) if resume else {}
        resumed_at = [*_steps(saved.get("resumed_at")), trainer.num_timesteps] if resume else []
        saver = _PretrainCheckpoint(trainer, checkpoint, sidecar, config.checkpoint_freq, diagnostics, config.steps,
                                    wall_time_s=_seconds(saved.get("wall_time_s")) or 0.0, resumed_at=resumed_at)
        encoder = trainer.learn(config.steps, callback=[*diagnostics, *callback, saver], progress_bar=progress_bar,
                                log_interval=min(config.log_interval, config.steps))
        saver.save()  # the final checkpoint: a run killed from here on resumes at its last step and finishes again
        _drop_off_schedule(diagnostics, resumed_at)
        encoder.save(folder / "encoder.pt", overwrite=True)
        curves = diagnostic_curves(diagnostics)
        wall = saver.elapsed()
        write_json_atomically(sidecar, {"steps": trainer.num_timesteps, "callbacks": _histories(diagnostics),
                                        "curves": curves, "resumed_at": resumed_at, "wall_time_s": wall})
        checkpoint.unlink(missing_ok=True)  # last: the run is finished
        logger.close()
        return PretrainResult(encoder, folder / "encoder.pt", curves, resumed_at, wall)


def _pretrain_diagnostics(trainer: BisimPretrainer, every: int) -> list[BaseCallback]:
    """The pretraining's diagnostics every ``every`` steps (none for 0): the effective dimension, and the
    bisimulation residual for a bisimulation objective (a baseline has none)."""
    if not every:
        return []
    diagnostics: list[BaseCallback] = [EffectiveDimensionCallback(every)]
    if trainer.is_bisimulation:
        diagnostics.append(BisimResidualCallback(every))
    return diagnostics


def _resume_pretrain(trainer: BisimPretrainer, diagnostics: Sequence[BaseCallback], checkpoint: pathlib.Path,
                     sidecar: pathlib.Path, old_rows: list[dict[str, str]]) -> dict[str, Any]:
    """Load the checkpoint, the diagnostics' histories and the csv rows up to its step; return the sidecar's record."""
    trainer.load_checkpoint(checkpoint)
    saved = _read_json(sidecar)
    saved = saved if isinstance(saved, dict) else {}
    try:
        _check_histories(saved.get("callbacks", {}), str(sidecar))
    except ValueError as error:  # --force resumes a readable checkpoint of the same settings: name what to remove
        raise ModelFileError(f"{error}; remove {checkpoint} to start over") from None
    # the start's evaluation of each diagnostic recomputes the checkpoint step's values
    _restore_histories(diagnostics, saved.get("callbacks", {}), trainer.num_timesteps)
    _replay_csv(trainer.logger, old_rows, trainer.num_timesteps, "bisim/steps")
    print(f"resuming from {checkpoint} at pretraining step {trainer.num_timesteps}")
    return saved


def _steps(value: Any) -> list[int]:
    """The steps of a saved ``resumed_at`` (what is not a list of integers reads as none)."""
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return []
    return list(value)


def _seconds(value: Any) -> float | None:
    """A saved ``wall_time_s`` (what is not a finite number >= 0 reads as unknown, None)."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0
    return float(value) if ok else None


def finished_pretrain(out: str | os.PathLike) -> dict[str, dict[str, list]] | None:
    """The diagnostics' curves of a finished pretraining run in ``out`` (None when it has not finished)."""
    folder = pathlib.Path(out)
    saved = _read_json(folder / "diagnostics.json")
    if not (folder / "encoder.pt").is_file() or (folder / "checkpoint.pt").exists() or not isinstance(saved, dict):
        return None
    curves = saved.get("curves", {})
    return curves if isinstance(curves, dict) else {}


# ----------------------------------------------------------------------------- TD3BC
class _Evaluation(NormalizedScoreEvalCallback):
    """The periodic evaluation of :func:`run_train`: every ``eval_freq`` steps before the last one (the final
    evaluation, with its own number of episodes, is run after ``learn``)."""

    def __init__(self, env_id: str | gym.Env, eval_freq: int, n_eval_episodes: int, seed: int, last_step: int):
        super().__init__(env_id, eval_freq=max(eval_freq, 1), n_eval_episodes=n_eval_episodes, seed=seed)
        self.periodic = eval_freq > 0
        self.last_step = last_step

    def _on_step(self) -> bool:
        if self.periodic and self.num_timesteps % self.eval_freq == 0 and self.num_timesteps < self.last_step:
            self.evaluate()
        return True


def _policy_kwargs(encoder: pathlib.Path | None) -> dict[str, Any]:
    if encoder is None:
        return {}
    return dict(features_extractor_class=BisimEncoder, features_extractor_kwargs=dict(pretrained=str(encoder)))


def _check_algo(config: TrainConfig, dataset: OfflineDataset) -> None:
    """An image dataset trains DrQ+BC, a state dataset TD3BC; an encoder file must fit the observations."""
    images = isinstance(dataset, ImageDataset)
    if images != (config.algo == "drqbc"):
        kind = "an image dataset" if images else "a state dataset"
        raise ValueError(f"{dataset.source}: algo {config.algo!r} cannot train on {kind}; expected algo "
                         f"{'drqbc' if images else 'td3bc'}")
    if config.encoder is not None:  # a bad file or shape fails in one line
        (PixelBisimEncoder if images else BisimEncoder)(dataset.observation_space, pretrained=config.encoder)


def _new_model(config: TrainConfig, env_id: str | None, dataset: OfflineDataset, encoder: pathlib.Path | None,
               verbose: int) -> TD3BC:
    """A new TD3BC (``config.algo == "td3bc"``) or DrQBC on the dataset, on the frozen ``encoder`` when given."""
    if config.algo == "td3bc":
        return TD3BC("MlpPolicy", env_id, dataset=dataset, seed=config.seed, device=config.device,
                     policy_kwargs=_policy_kwargs(encoder), verbose=verbose, **config.td3bc)
    kwargs = dict(config.td3bc)
    policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})  # DRQBC_PRESET holds the MLPs' widths
    if encoder is not None:
        policy_kwargs.update(features_extractor_class=PixelBisimEncoder,
                             features_extractor_kwargs=dict(pretrained=str(encoder)))
    # no env: DrQBC takes its spaces from the dataset (the pixel env is for evaluation only)
    return DrQBC("MlpPolicy", None, dataset=dataset, seed=config.seed, device=config.device,
                 policy_kwargs=policy_kwargs, verbose=verbose, **kwargs)


def pixel_eval_env(env_id: str, dataset: ImageDataset) -> gym.Env:
    """The env an image dataset's policy is evaluated in: :func:`make_pixel_env` with the dataset's image size,
    lighting and frame stack (the camera is the datasets' camera 0)."""
    pixels = dataset.metadata.get("pixels") or {}
    lighting = str(pixels.get("lighting", "fast"))
    try:
        return make_pixel_env(env_id, dataset.image_shape[-1], frame_stack=dataset.frame_stack, lighting=lighting)
    except gym.error.Error as error:
        raise ValueError(f"{dataset.source}: cannot evaluate in env {env_id!r} with pixel observations ({error}); "
                         "pass eval_freq=-1 to train without evaluation") from None


def _make_evaluation(config: TrainConfig, env_id: str | None, dataset: OfflineDataset) -> _Evaluation | None:
    if config.eval_freq < 0 or env_id is None:
        return None
    env: str | gym.Env = pixel_eval_env(env_id, dataset) if isinstance(dataset, ImageDataset) else env_id
    return _Evaluation(env, config.eval_freq, config.eval_episodes, config.seed, config.steps)


def _copy_encoder(source: pathlib.Path, folder: pathlib.Path) -> pathlib.Path:
    """``folder/encoder.pt``, a copy of ``source`` (the run records the encoder it trained on)."""
    target = folder / "encoder.pt"
    if not target.exists() or not target.samefile(source):
        write_file_atomically(target, lambda tmp: shutil.copyfile(source, tmp))
    return target


def _encoder_stage(config: TrainConfig, folder: pathlib.Path, dataset: OfflineDataset, resume: bool,
                   progress_bar: bool, verbose: int) -> tuple[pathlib.Path | None, dict[str, dict[str, list]],
                                                          dict[str, Any]]:
    """The encoder TD3BC trains on (pretrained first when asked, in ``folder/pretrain``), the pretraining's curves
    and its ``wall_time_s`` / ``resumed_at`` (empty without pretraining).

    :param resume: the run goes on from where it stopped (else every stage starts over)
    """
    pretrain = config.pretrain_config()
    if pretrain is not None:
        stage = folder / "pretrain"
        curves = finished_pretrain(stage) if resume else None
        if curves is None:
            curves = run_pretrain(pretrain, stage, dataset=dataset, force=not resume, progress_bar=progress_bar,
                                  verbose=verbose).diagnostics
        saved = _read_json(stage / "diagnostics.json")
        saved = saved if isinstance(saved, dict) else {}
        timing = {"wall_time_s": _seconds(saved.get("wall_time_s")), "resumed_at": _steps(saved.get("resumed_at"))}
        return _copy_encoder(stage / "encoder.pt", folder), curves, timing
    if config.encoder is not None:
        source = pathlib.Path(config.encoder)
        if not source.is_file():
            raise FileNotFoundError(f"encoder {source}: no such file")
        return (folder / "encoder.pt" if resume else _copy_encoder(source, folder)), {}, {}
    return None, {}, {}


def _eval_record(evaluation: NormalizedScoreEvalCallback | None) -> dict[str, list]:
    if evaluation is None:
        return {"steps": [], "normalized_scores": [], "mean_returns": []}
    return {"steps": list(evaluation.timesteps), "normalized_scores": list(evaluation.normalized_scores),
            "mean_returns": list(evaluation.mean_rewards)}


def _final_evaluation(model: TD3BC, evaluation: _Evaluation | None, episodes: int) -> None:
    if evaluation is None:
        return
    if getattr(evaluation, "model", None) is None:  # learn did not run: the checkpoint was at the last step already
        evaluation.init_callback(model)
    evaluation.num_timesteps = model.num_timesteps
    evaluation.n_eval_episodes = episodes
    evaluation.evaluate()


def run_train(config: TrainConfig, out: str | os.PathLike, *, dataset: OfflineDataset | None = None,
              force: bool = False, progress_bar: bool = False, verbose: int = 0, allow_pickle: bool = False,
              callback: Sequence[BaseCallback] = ()) -> TrainResult:
    """Train TD3BC in the run folder ``out`` (pretraining first when asked; resuming from a checkpoint), evaluate it
    and save ``model.zip`` and ``result.json``.

    :param config: the run's settings
    :param out: the run folder
    :param dataset: the dataset, when already loaded (else ``config.dataset`` is loaded)
    :param force: replace a finished run's ``model.zip`` (or another kind of run's files) / start over from a
        checkpoint of other settings (one of these settings is resumed)
    :param progress_bar: show progress bars
    :param verbose: 1 prints the logs
    :param allow_pickle: let the checkpoint's SB3 entries be unpickled (only for checkpoints you trust)
    :param callback: more callbacks for ``learn`` (their state is not checkpointed)
    :return: the model, its file, the evaluations and the pretraining's curves
    """
    # bad input fails here, before any folder is made
    if dataset is None:
        dataset = load_dataset(config.dataset, env=config.env_id, frame_stack=config.frame_stack)
    if len(dataset) == 0:
        raise ValueError(f"{dataset.source}: the dataset is empty")
    env_id = config.env_id or dataset.env_id
    if config.eval_freq >= 0 and env_id is None:
        raise ValueError(f"{dataset.source}: the dataset names no env to evaluate in: pass an env id, or eval_freq=-1")
    _check_algo(config, dataset)
    _check_batch_fits(config.td3bc.get("batch_size", 256), dataset, f"{config.algo.upper()}: batch_size")
    if config.pretrain is not None:
        _check_batch_fits(config.pretrain.get("batch_size", 256), dataset, "pretraining: batch_size", pairs=True)
    if config.encoder is not None and config.algo == "td3bc":
        read_encoder_file(config.encoder)  # a bad encoder file (NaN weights, a bad config) fails before any folder
    config = dataclasses.replace(config, env_id=env_id)  # run.json names the env (``sb3-bisim evaluate`` reads it)
    with _run_folder(out, _TRAIN, config, force) as (folder, resume):
        encoder, curves, pretrain_timing = _encoder_stage(config, folder, dataset, resume, progress_bar, verbose)
        checkpoint = folder / "checkpoint.zip"
        model, state = _train_model(config, checkpoint, dataset, encoder, allow_pickle, verbose)
        evaluation = _make_evaluation(config, env_id, dataset)
        tracked = [evaluation] if evaluation is not None else []
        resumed_at: list[int] = []
        if state is not None:
            _restore_histories(tracked, state["callbacks"], model.num_timesteps + 1)
            resumed_at = state["resumed_at"] = [*_steps(state.get("resumed_at")), model.num_timesteps]
            print(f"resuming from {checkpoint} at step {model.num_timesteps}")
        saver = _TrainCheckpoint(checkpoint, config.checkpoint_freq, tracked,
                                 wall_time_s=state["wall_time_s"] if state else 0.0, resume_state=state)
        remaining = config.steps - model.num_timesteps
        if remaining > 0:
            model.learn(remaining, callback=[*tracked, *callback, saver], log_interval=config.log_interval,
                        reset_num_timesteps=state is None, progress_bar=progress_bar)
        if not (state or {}).get("evaluated"):  # else the final checkpoint holds the final evaluation already
            _final_evaluation(model, evaluation, config.final_eval_episodes or config.eval_episodes)
            _final_checkpoint(saver, model)
        result = _finish_train(model, folder, _eval_record(evaluation), curves, resumed_at, saver.elapsed(),
                               pretrain_timing)
        checkpoint.unlink(missing_ok=True)  # last: the run is finished
        model.logger.close()
        if evaluation is not None:
            evaluation.eval_env.close()  # this run's env: its renderer goes now, not when the collector gets to it
        return result


def _train_model(config: TrainConfig, checkpoint: pathlib.Path, dataset: OfflineDataset, encoder: pathlib.Path | None,
                 allow_pickle: bool, verbose: int) -> tuple[TD3BC, dict[str, Any] | None]:
    """The model, logging to the run folder: loaded from ``checkpoint`` with its resume state (and the interrupted
    run's csv rows up to its step), or new (state None)."""
    folder = checkpoint.parent
    if not checkpoint.exists():
        model = _new_model(config, config.env_id, dataset, encoder, verbose)
        model.set_logger(make_logger(folder, verbose))
        return model, None
    old_rows = _read_csv(folder / "progress.csv")  # read before the logger truncates it
    state = read_resume_state(checkpoint)
    algo = DrQBC if config.algo == "drqbc" else TD3BC
    model = algo.load(checkpoint, dataset=dataset, device=config.device, allow_pickle=allow_pickle)
    try:
        check_finite_tensors(model.policy.state_dict(), f"{checkpoint}: member policy.pth")
    except ValueError as error:  # never written by a run (it checks before saving): an edited or damaged file
        raise ModelFileError(f"{error}; remove {checkpoint} to start over") from None
    model.set_logger(make_logger(folder, verbose))
    _replay_csv(model.logger, old_rows, model.num_timesteps, "time/total_timesteps")
    return model, state


def _final_checkpoint(saver: _TrainCheckpoint, model: TD3BC) -> None:
    """The checkpoint after the final evaluation: a run killed while writing its result resumes from it and only
    writes the result again (the same model, the same evaluations)."""
    if getattr(saver, "model", None) is None:  # learn did not run
        saver.init_callback(model)
    saver.save(model.num_timesteps, evaluated=True)


def _finish_train(model: TD3BC, folder: pathlib.Path, evaluations: dict[str, list], curves: dict[str, dict[str, list]],
                  resumed_at: list[int], wall: float, pretrain_timing: dict[str, Any]) -> TrainResult:
    """Write ``model.zip``, then ``result.json`` (each atomically; the final checkpoint is still there, so a kill
    in between leaves a folder that the rerun finishes)."""
    model_path = folder / "model.zip"
    write_file_atomically(model_path, lambda tmp: _save_to(model, tmp))
    result = TrainResult(model, model_path, evaluations, curves, resumed_at, wall,
                         pretrain_timing.get("wall_time_s"), pretrain_timing.get("resumed_at", []))
    write_json_atomically(folder / "result.json", dict(
        final_normalized_score=result.final_normalized_score, eval=result.evaluations, diagnostics=curves,
        resumed_at=resumed_at, wall_time_s=wall, steps=model.num_timesteps,
        pretrain_wall_time_s=result.pretrain_wall_time_s, pretrain_resumed_at=result.pretrain_resumed_at))
    return result


def _save_to(model: TD3BC, tmp: pathlib.Path) -> None:
    with open(tmp, "wb") as file:
        model.save(file)


def load_run_config(folder: str | os.PathLike) -> dict[str, Any]:
    """The ``run.json`` of a run folder (``FileNotFoundError`` when there is none)."""
    path = pathlib.Path(folder) / "run.json"
    payload = _read_json(path)
    if not isinstance(payload, dict):
        raise FileNotFoundError(f"{path}: no readable run.json")
    return payload


__all__ = [
    "RESUME_MEMBER",
    "PretrainConfig",
    "PretrainResult",
    "RunFolderError",
    "TrainConfig",
    "TrainResult",
    "diagnostic_curves",
    "load_run_config",
    "read_resume_state",
    "rng_state",
    "run_pretrain",
    "run_train",
    "set_rng_state",
]
