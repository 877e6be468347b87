"""An offline replay buffer for image datasets: frame stacks gathered by index at sample time, and n-step returns."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_bisim.buffers import OfflineReplayBuffer, scale_actions
from sb3_bisim.data.dataset import OfflineDataset
from sb3_bisim.data.image_dataset import ImageDataset
from sb3_bisim.data.loading import as_dataset
from sb3_bisim.errors import DatasetError


def n_step_windows(ends: np.ndarray, n_step: int) -> np.ndarray:
    """How many rows each row's n-step window spans: ``n_step``, or fewer where its episode ends first.

    :param ends: ``(N,)`` bool, the rows that end an episode (terminal, timeout or a break)
    :param n_step: n
    :return: ``(N,)`` int64 in ``[1, n_step]``
    """
    n = len(ends)
    # rows to the end of the episode, the row itself included: distance to the next end row, plus one
    next_end = np.minimum.accumulate(np.where(ends, np.arange(n), n)[::-1])[::-1]
    return np.minimum(n_step, next_end - np.arange(n) + 1).astype(np.int64)


class PixelReplayBuffer(OfflineReplayBuffer):
    """``OfflineReplayBuffer`` for an :class:`~sb3_bisim.data.image_dataset.ImageDataset`, without copying frames.

    The dataset's single frames ``(M, 3, H, W)`` uint8 are kept once (a reference, not a copy); a sampled row's
    observation is the stack of its ``k`` last frames, gathered by index (an episode's first frame repeated at its
    start), so memory stays close to the frames' bytes instead of ``2 N`` stacks. Observations reach the policy
    as uint8 tensors ``(B, 3k, H, W)``; the features extractor scales them.

    With ``n_step > 1`` a sample is DrQ-v2's n-step transition: ``rewards`` is ``sum_m gamma^m r_{t+m}`` over up to
    ``n_step`` rows of the episode, ``next_observations`` the stack after the window's last row, ``dones`` that
    row's terminal flag and ``discounts`` ``gamma^L`` for a window of ``L`` rows (shorter at an episode's end).

    :param buffer_size: ignored (the buffer holds the whole dataset)
    :param observation_space: ``Box(0, 255, (3k, H, W), uint8)``, the dataset's
    :param action_space: the action space; actions are stored scaled to [-1, 1]
    :param device: PyTorch device of the samples
    :param n_envs: must be 1
    :param optimize_memory_usage: must be False
    :param handle_timeout_termination: kept for SB3 compatibility; timeouts are never dones
    :param dataset: an ``ImageDataset`` (or a path / id that loads as one); None for an empty placeholder
    :param n_step: n of the n-step returns (1: plain transitions, ``discounts`` None)
    :param gamma: the discount of the n-step returns
    :param generator: the CPU ``torch.Generator`` the rows are drawn with (the frames stay in host memory, so the
        rows are drawn there whatever the device); default: a new one, seeded by :meth:`seed_sampler` (TD3BC and
        DrQBC seed it from the model's seed and checkpoint its state)
    """

    def __init__(self, buffer_size: int, observation_space: spaces.Space, action_space: spaces.Space,
                 device: th.device | str = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True, dataset: OfflineDataset | str | os.PathLike | None = None,
                 n_step: int = 1, gamma: float = 0.99, generator: th.Generator | None = None):
        if int(n_step) < 1:
            raise ValueError(f"PixelReplayBuffer: n_step: expected a positive integer, got {n_step}")
        self.n_step, self.gamma = int(n_step), float(gamma)
        self.image_dataset: ImageDataset | None = None
        super().__init__(buffer_size, observation_space, action_space, device, n_envs, optimize_memory_usage,
                         handle_timeout_termination, dataset=dataset, device_sampling=False)
        self.generator = generator if generator is not None else th.Generator()

    def load_dataset(self, dataset: OfflineDataset | str | os.PathLike) -> None:
        """Hold ``dataset``'s frames by reference and its per-row arrays (no frame is copied)."""
        dataset = as_dataset(dataset)
        if not isinstance(dataset, ImageDataset):
            raise DatasetError(f"{dataset.source}: PixelReplayBuffer expected an image dataset (frames), got a state "
                               f"dataset of observations {dataset.observations.shape}; use OfflineReplayBuffer")
        if tuple(self.obs_shape) != tuple(dataset.observations.shape[1:]):
            raise DatasetError(f"{dataset.source}: key 'observations': expected frame stacks of shape {self.obs_shape} "
                               f"(the observation space), got {dataset.observations.shape[1:]}")
        n = len(dataset)
        assert isinstance(self.action_space, spaces.Box)
        self.image_dataset = dataset
        self.actions = scale_actions(dataset.actions, self.action_space.low, self.action_space.high).reshape(n, 1, -1)
        self.rewards = dataset.rewards.reshape(n, 1)
        self.dones = dataset.terminals.astype(np.float32).reshape(n, 1)
        self.timeouts = np.zeros((n, 1), dtype=np.float32)
        self.windows = n_step_windows(dataset.episode_ends(), self.n_step)
        # the parent's observation arrays stay the tiny placeholders: stacks are gathered in _get_samples
        self.buffer_size = n
        self.dataset_size = n
        self.pos = 0
        self.full = True

    def stacked(self, rows: np.ndarray, next_obs: bool = False) -> np.ndarray:
        """The ``(B, 3k, H, W)`` uint8 observation (or next observation) stacks of ``rows``."""
        assert self.image_dataset is not None
        source = self.image_dataset.next_observations if next_obs else self.image_dataset.observations
        return source[rows]

    def n_step_targets(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The last row of each row's n-step window, its discounted reward sum, its terminal flag and ``gamma^L``.

        :param rows: ``(B,)`` row indices
        """
        length = self.windows[rows]
        offsets = np.arange(self.n_step)
        inside = offsets[None, :] < length[:, None]
        index = np.minimum(rows[:, None] + offsets[None, :], self.dataset_size - 1)
        rewards = (self.rewards[index, 0] * inside * self.gamma ** offsets[None, :]).sum(axis=1, keepdims=True)
        last = rows + length - 1
        return last, rewards.astype(np.float32), self.dones[last], (self.gamma ** length)[:, None].astype(np.float32)

    def sample_rows(self, batch_size: int, high: int | None = None) -> np.ndarray:
        """``batch_size`` uniform row indices in ``[0, high)`` (default: the dataset's rows), drawn on the host with
        :attr:`generator`.

        :param batch_size: how many
        :param high: the bound (e.g. the number of cached feature copies)
        """
        if self.dataset_size == 0:
            raise RuntimeError("PixelReplayBuffer is empty: pass dataset=... or call load_dataset(dataset) first")
        bound = self.dataset_size if high is None else int(high)
        return th.randint(bound, (batch_size,), generator=self.generator).numpy()

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """A uniform batch drawn on the host (:meth:`sample_rows`): the frames stay in host memory and only the
        batch's stacks are gathered and moved to the device."""
        return self.samples_at_rows(self.sample_rows(batch_size), env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        return self.samples_at_rows(batch_inds, env=env)

    def samples_at_rows(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """The transitions (n-step ones with ``n_step > 1``) at the row indices ``batch_inds``, on the device.

        :param batch_inds: ``(B,)`` row indices
        :param env: SB3's VecNormalize of the rewards, if any
        """
        batch_inds = np.asarray(batch_inds)
        obs = self.stacked(batch_inds)
        if self.n_step == 1:
            next_obs = self.stacked(batch_inds, next_obs=True)
            data: tuple[Any, ...] = (obs, self.actions[batch_inds, 0], next_obs, self.dones[batch_inds],
                                     self._normalize_reward(self.rewards[batch_inds], env))
            return ReplayBufferSamples(*tuple(map(self.to_torch, data)))
        last, rewards, dones, discounts = self.n_step_targets(batch_inds)
        data = (obs, self.actions[batch_inds, 0], self.stacked(last, next_obs=True), dones,
                self._normalize_reward(rewards, env), discounts)
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))

    def __setstate__(self, state: dict[str, Any]) -> None:
        saved = state.get("generator")
        super().__setstate__(state)
        self.generator = th.Generator()  # always a host generator here (the parent's only with device sampling)
        self.set_sampler_state(saved)
