"""The training run, :func:`run_train`: TD3BC (or DrQ+BC on images) in its run folder, on raw states, on an
encoder file or on an encoder pretrained first (:func:`~sb3_bisim.experiment.run_pretrain` in ``<out>/pretrain``),
evaluated, checkpointed and resumed exactly, saved as ``model.zip`` and ``result.json``."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
from collections.abc import Sequence
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from sb3_bisim.checks import check_finite_tensors
from sb3_bisim.data import OfflineDataset, load_dataset
from sb3_bisim.data.image_dataset import ImageDataset
from sb3_bisim.drqbc import DrQBC
from sb3_bisim.encoders import BisimEncoder, PixelBisimEncoder
from sb3_bisim.errors import ModelFileError
from sb3_bisim.experiment.checkpoints import TrainCheckpoint, read_resume_state, saved_seconds, saved_steps
from sb3_bisim.experiment.configs import TrainConfig, check_batch_fits
from sb3_bisim.experiment.evaluation import eval_record, final_evaluation, make_evaluation
from sb3_bisim.experiment.folders import TRAIN_RUN, read_json, run_folder
from sb3_bisim.experiment.histories import read_csv, replay_csv, restore_histories
from sb3_bisim.experiment.pretrain_run import finished_pretrain, run_pretrain
from sb3_bisim.files import write_file_atomically, write_json_atomically
from sb3_bisim.logger import make_logger
from sb3_bisim.td3bc import TD3BC

__all__ = ["TrainResult", "run_train"]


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
    check_batch_fits(config.td3bc.get("batch_size", 256), dataset, f"{config.algo.upper()}: batch_size")
    if config.pretrain is not None:
        check_batch_fits(config.pretrain.get("batch_size", 256), dataset, "pretraining: batch_size", pairs=True)
    config = dataclasses.replace(config, env_id=env_id)  # run.json names the env (``sb3-bisim evaluate`` reads it)
    with run_folder(out, TRAIN_RUN, config, force) as (folder, resume):
        encoder, curves, pretrain_timing = _encoder_stage(config, folder, dataset, resume, progress_bar, verbose)
        checkpoint = folder / "checkpoint.zip"
        model, state = _train_model(config, checkpoint, dataset, encoder, allow_pickle, verbose)
        evaluation = make_evaluation(config, env_id, dataset)
        tracked = [evaluation] if evaluation is not None else []
        resumed_at: list[int] = []
        if state is not None:
            restore_histories(tracked, state["callbacks"], model.num_timesteps + 1)
            resumed_at = state["resumed_at"] = [*saved_steps(state.get("resumed_at")), model.num_timesteps]
            print(f"resuming from {checkpoint} at step {model.num_timesteps}")
        saver = TrainCheckpoint(checkpoint, config.checkpoint_freq, tracked,
                                wall_time_s=state["wall_time_s"] if state else 0.0, resume_state=state)
        remaining = config.steps - model.num_timesteps
        if remaining > 0:
            model.learn(remaining, callback=[*tracked, *callback, saver], log_interval=config.log_interval,
                        reset_num_timesteps=state is None, progress_bar=progress_bar)
        if not (state or {}).get("evaluated"):  # else the final checkpoint holds the final evaluation already
            final_evaluation(model, evaluation, config.final_eval_episodes or config.eval_episodes)
            _final_checkpoint(saver, model)
        result = _finish_train(model, folder, eval_record(evaluation), curves, resumed_at, saver.elapsed(),
                               pretrain_timing)
        checkpoint.unlink(missing_ok=True)  # last: the run is finished
        model.logger.close()
        if evaluation is not None:
            evaluation.eval_env.close()  # this run's env: its renderer goes now, not when the collector gets to it
        return result


def _check_algo(config: TrainConfig, dataset: OfflineDataset) -> None:
    """An image dataset trains DrQ+BC, a state dataset TD3BC; an encoder file must fit the observations."""
    images = isinstance(dataset, ImageDataset)
    if images != (config.algo == "drqbc"):
        kind = "an image dataset" if images else "a state dataset"
        raise ValueError(f"{dataset.source}: algo {config.algo!r} cannot train on {kind}; expected algo "
                         f"{'drqbc' if images else 'td3bc'}")
    if config.encoder is not None:  # a bad file (NaN weights, a bad config) or shape fails here, before any folder
        (PixelBisimEncoder if images else BisimEncoder)(dataset.observation_space, pretrained=config.encoder)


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
        saved = read_json(stage / "diagnostics.json")
        saved = saved if isinstance(saved, dict) else {}
        timing = {"wall_time_s": saved_seconds(saved.get("wall_time_s")), "resumed_at": saved_steps(saved.get("resumed_at"))}
        return _copy_encoder(stage / "encoder.pt", folder), curves, timing
    if config.encoder is not None:
        source = pathlib.Path(config.encoder)
        if not source.is_file():
            raise FileNotFoundError(f"encoder {source}: no such file")
        return (folder / "encoder.pt" if resume else _copy_encoder(source, folder)), {}, {}
    return None, {}, {}


def _copy_encoder(source: pathlib.Path, folder: pathlib.Path) -> pathlib.Path:
    """``folder/encoder.pt``, a copy of ``source`` (the run records the encoder it trained on)."""
    target = folder / "encoder.pt"
    if not target.exists() or not target.samefile(source):
        write_file_atomically(target, lambda tmp: shutil.copyfile(source, tmp))
    return target


def _train_model(config: TrainConfig, checkpoint: pathlib.Path, dataset: OfflineDataset, encoder: pathlib.Path | None,
                 allow_pickle: bool, verbose: int) -> tuple[TD3BC, dict[str, Any] | None]:
    """The model, logging to the run folder: loaded from ``checkpoint`` with its resume state (and the interrupted
    run's csv rows up to its step), or new (state None)."""
    folder = checkpoint.parent
    if not checkpoint.exists():
        model = _new_model(config, config.env_id, dataset, encoder, verbose)
        model.set_logger(make_logger(folder, verbose))
        return model, None
    old_rows = read_csv(folder / "progress.csv")  # read before the logger truncates it
    state = read_resume_state(checkpoint)
    algo = DrQBC if config.algo == "drqbc" else TD3BC
    model = algo.load(checkpoint, dataset=dataset, device=config.device, allow_pickle=allow_pickle)
    try:
        check_finite_tensors(model.policy.state_dict(), f"{checkpoint}: member policy.pth")
    except ValueError as error:  # never written by a run (it checks before saving): an edited or damaged file
        raise ModelFileError(f"{error}; remove {checkpoint} to start over") from None
    model.set_logger(make_logger(folder, verbose))
    replay_csv(model.logger, old_rows, model.num_timesteps, "time/total_timesteps")
    return model, state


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


def _policy_kwargs(encoder: pathlib.Path | None) -> dict[str, Any]:
    if encoder is None:
        return {}
    return dict(features_extractor_class=BisimEncoder, features_extractor_kwargs=dict(pretrained=str(encoder)))


def _final_checkpoint(saver: TrainCheckpoint, model: TD3BC) -> None:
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
