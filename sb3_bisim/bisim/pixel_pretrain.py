"""Pretraining of the image encoder (:class:`~sb3_bisim.pixel_extractors.PixelBisimEncoder`) with SimSR, MICo or a
baseline (CURL, DRIML, HOMER, inverse model).

:func:`pretrain_pixel_encoder` is :func:`~sb3_bisim.bisim.pretrain.pretrain_encoder` for an image dataset
(``pretrain_encoder`` itself hands image datasets here). The pretrainer is a
:class:`~sb3_bisim.bisim.pretrain.BisimPretrainer` whose data are gathered per batch: a batch's frame stacks are
read from the dataset by index (:class:`~sb3_bisim.data.image_dataset.ImageDataset`), moved to the device and
random-shifted (DrQ's augmentation, pad 4 by default; observations and next observations shifted independently).
The losses, the EMA target, ``latent_dynamics=True`` (the authors' 5-member ensemble of
:mod:`sb3_bisim.bisim.dynamics`), the checkpoints, callbacks and logging are the state pretrainer's.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_bisim.bisim.objective import AUTO
from sb3_bisim.bisim.pretrain import DATASET_PRETRAINERS, BisimPretrainer, make_objective
from sb3_bisim.data.image_dataset import ImageDataset
from sb3_bisim.data.loading import as_dataset
from sb3_bisim.pixel_extractors import PixelBisimEncoder, random_shift

__all__ = ["AugmentedStacks", "PixelBisimPretrainer", "pretrain_pixel_encoder"]


class AugmentedStacks:
    """Stands in for a tensor of all observations: ``stacks[index]`` gathers the rows' frame stacks, moves them to the
    device and random-shifts them (a float tensor in [0, 255]).

    :param stacks: the dataset's :class:`~sb3_bisim.data.image_dataset.StackedFrames`
    :param device: the device of the batches
    :param pad: the random shift's pad (0: no augmentation)
    :param generator: draws the shifts
    """

    def __init__(self, stacks: Any, device: th.device, pad: int, generator: th.Generator):
        self.stacks, self.device, self.pad, self.generator = stacks, device, int(pad), generator

    def __len__(self) -> int:
        return len(self.stacks)

    def __getitem__(self, index: th.Tensor) -> th.Tensor:
        rows = index.detach().cpu().numpy() if isinstance(index, th.Tensor) else np.asarray(index)
        batch = th.as_tensor(self.stacks[rows]).to(self.device)
        return random_shift(batch.float(), self.pad, self.generator)


class PixelBisimPretrainer(BisimPretrainer):
    """:class:`BisimPretrainer` on an image dataset: a :class:`PixelBisimEncoder`, batches gathered and augmented per
    step. The arguments are :func:`pretrain_pixel_encoder`'s. Every objective of the state pretrainer trains here:
    SimSR and MICo (with ``latent_dynamics``), and the baselines CURL (its two views: two random shifts), DRIML,
    HOMER and the inverse model (on random-shifted stacks)."""

    def __init__(self, dataset: Any, objective: str = "simsr", expectile: float | None = None,
                 reward_scaling: str | None = AUTO, reward_scale: float | None = None, gamma: float = 0.99,
                 batch_size: int = 256, learning_rate: float = 3e-4, target_update: float = 0.05, beta: float = 0.1,
                 terminal_mask: bool = False, latent_dynamics: bool = False, dynamics_target: str = "sample",
                 augmentation_pad: int = 4,
                 objective_kwargs: dict[str, Any] | None = None, encoder_kwargs: dict[str, Any] | None = None,
                 seed: int = 0, device: th.device | str = "auto", logger: Logger | None = None,
                 log_dir: str | None = None, verbose: int = 0):
        # BisimPretrainer.__init__ holds the whole dataset as tensors: the image pretrainer sets the same attributes
        self.dataset = dataset = as_dataset(dataset)
        if not isinstance(dataset, ImageDataset):
            raise ValueError(f"{dataset.source}: pretrain_pixel_encoder expected an image dataset, got states of shape "
                             f"{dataset.observations.shape}; use pretrain_encoder")
        if objective == "curl":
            objective_kwargs = {"augmentation": "shift", **dict(objective_kwargs or {})}
            if objective_kwargs["augmentation"] != "shift" or int(augmentation_pad) <= 0:
                raise ValueError(f"{dataset.source}: CURL on images: its two views are two random shifts, expected "
                                 f"objective_kwargs augmentation 'shift' and augmentation_pad > 0, got "
                                 f"{objective_kwargs['augmentation']!r} and {augmentation_pad}")
        self.objective = make_objective(dataset, objective, objective_kwargs, latent_dynamics, dict(
            expectile=expectile, reward_scaling=reward_scaling, reward_scale=reward_scale, gamma=gamma, beta=beta,
            terminal_mask=terminal_mask, terminal_next_state="true"))
        self._init_settings(latent_dynamics, dynamics_target, batch_size, learning_rate, target_update, terminal_mask,
                            "true", seed, device, logger, log_dir, verbose)
        self.augmentation_pad = int(augmentation_pad)
        self._init_networks(lambda: PixelBisimEncoder(dataset.observation_space, **dict(encoder_kwargs or {})))
        # per-row arrays on the device; the images are gathered per batch (a fresh random shift per gather)
        self.observations = AugmentedStacks(dataset.observations, self.device, self.augmentation_pad, self.generator)
        self.next_observations = AugmentedStacks(dataset.next_observations, self.device, self.augmentation_pad,
                                                 self.generator)
        rewards = th.as_tensor(dataset.rewards, device=self.device, dtype=th.float64)
        self.scaled_rewards = (self.objective.scale_rewards(rewards) if self.is_bisimulation else rewards).float()
        self.terminals = th.as_tensor(dataset.terminals, device=self.device)
        self.actions = th.as_tensor(dataset.actions.reshape(len(dataset), -1), device=self.device, dtype=th.float32)

    def _curl_views(self, index: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """CURL's anchor and positive on images: two independent random shifts of rows ``index``'s frame stacks."""
        return self.observations[index], self.observations[index]

    def _settings(self) -> dict[str, Any]:
        return {**super()._settings(), "augmentation_pad": self.augmentation_pad, "frame_stack": self.dataset.frame_stack}

    def learn(self, *args: Any, **kwargs: Any) -> PixelBisimEncoder:  # type: ignore[override]
        """:meth:`BisimPretrainer.learn`; the encoder's metadata also records the random shift's pad."""
        encoder = super().learn(*args, **kwargs)
        encoder.metadata["augmentation_pad"] = self.augmentation_pad
        return encoder  # type: ignore[return-value]


#: ``pretrain_encoder(image_dataset, ...)`` trains a PixelBisimEncoder
DATASET_PRETRAINERS[ImageDataset] = PixelBisimPretrainer


def pretrain_pixel_encoder(
    dataset: Any,
    objective: str = "simsr",
    expectile: float | None = None,
    reward_scaling: str | None = AUTO,
    reward_scale: float | None = None,
    gamma: float = 0.99,
    steps: int = 100_000,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    target_update: float = 0.05,
    beta: float = 0.1,
    terminal_mask: bool = False,
    latent_dynamics: bool = False,
    dynamics_target: str = "sample",
    augmentation_pad: int = 4,
    objective_kwargs: dict[str, Any] | None = None,
    encoder_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
    device: th.device | str = "auto",
    callback: MaybeCallback = None,
    progress_bar: bool = False,
    logger: Logger | None = None,
    log_dir: str | None = None,
    log_interval: int = 1000,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_freq: int = 10_000,
    verbose: int = 0,
) -> PixelBisimEncoder:
    """Pretrain a :class:`PixelBisimEncoder` on an image dataset, on random-shifted frame stacks, with SimSR, MICo or
    a baseline (``"curl"``, ``"driml"``, ``"homer"``, ``"inverse"``).

    The arguments are :func:`~sb3_bisim.bisim.pretrain.pretrain_encoder`'s (same defaults: SimSR with RS and
    expectile 0.6, MICo with raw rewards and expectile 0.7); the true next states are bootstrapped through. CURL's
    two views are two random shifts (``augmentation_pad`` > 0).

    :param dataset: an :class:`ImageDataset`, or a pixel dataset id / file / V-D4RL folder
    :param latent_dynamics: add the authors' latent dynamics ensemble (the paper uses it for MICo on pixels)
    :param dynamics_target: ``"sample"`` (the authors') or ``"mean"``: the dynamics model's next latent in the
        bisimulation target (see :func:`~sb3_bisim.bisim.pretrain.pretrain_encoder`)
    :param augmentation_pad: pad of the random shift (DrQ: 4; 0 turns augmentation off, not allowed for CURL)
    :param objective_kwargs: a baseline's settings (:class:`~sb3_bisim.bisim.objective.RepresentationObjective`)
    :param encoder_kwargs: ``PixelBisimEncoder`` arguments (``features_dim``, ``n_filters``, ``n_layers``)
    :return: the trained online encoder (trainable), with ``metadata`` and ``target_state_dict`` set
    """
    trainer = PixelBisimPretrainer(dataset, objective=objective, expectile=expectile, reward_scaling=reward_scaling,
                                   reward_scale=reward_scale, gamma=gamma, batch_size=batch_size,
                                   learning_rate=learning_rate, target_update=target_update, beta=beta,
                                   terminal_mask=terminal_mask, latent_dynamics=latent_dynamics,
                                   dynamics_target=dynamics_target, augmentation_pad=augmentation_pad,
                                   objective_kwargs=objective_kwargs, encoder_kwargs=encoder_kwargs, seed=seed,
                                   device=device, logger=logger, log_dir=log_dir, verbose=verbose)
    return trainer.learn(steps, callback=callback, progress_bar=progress_bar, log_interval=log_interval,
                         checkpoint_path=checkpoint_path, checkpoint_freq=checkpoint_freq)
