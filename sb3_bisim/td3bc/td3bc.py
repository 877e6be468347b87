"""TD3+BC (Fujimoto & Gu, 2021) as a subclass of SB3's TD3 that learns from an offline dataset."""

from __future__ import annotations

import collections
import inspect
import io
import os
import pathlib
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule, TrainFreq
from stable_baselines3.common.utils import polyak_update, update_learning_rate
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.td3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TD3Policy
from torch.nn import functional as F

from sb3_bisim.bisim.objective import BisimObjective
from sb3_bisim.bisim.pretrain import pretrain_encoder
from sb3_bisim.buffers import OfflineReplayBuffer
from sb3_bisim.checks import check_number
from sb3_bisim.data.dataset import OfflineDataset
from sb3_bisim.data.loading import as_dataset
from sb3_bisim.errors import TrainingDivergedError
from sb3_bisim.extractors import BaseEncoder, BisimEncoder, NormalizedFlattenExtractor
from sb3_bisim.safe_load import (
    ARRAY,
    BOUNDED_BOX,
    BOX,
    FLAG,
    NONE,
    SCHEDULE,
    TEXT,
    TRAIN_FREQ,
    Expect,
    activation_classes,
    add_safe_description,
    class_among,
    keywords_of,
    mapping,
    number,
    one_of,
    plain,
    read_model_zip,
    safe_custom_objects,
    sequence_of,
    subclass_of,
)
from sb3_bisim.utils import write_file_atomically

#: ``pretrain`` settings that ``save`` leaves out (objects of this process: callbacks hold locks and the model)
_PROCESS_BOUND_PRETRAIN_KEYS = ("callback", "logger")
#: values of ``TD3BC(reward_scaling=...)``: raw rewards, the paper's min-max RS, or zero mean and unit std
REWARD_SCALINGS = (None, "minmax", "standardize")

SelfTD3BC = TypeVar("SelfTD3BC", bound="TD3BC")


class DatasetSpacesEnv(gym.Env):
    """Stands in for the env when ``TD3BC`` is given none: the dataset's spaces, and no steps.

    ``reset`` returns the dataset's first state (SB3 resets once before learning);
    ``step`` raises, since offline training never steps an env.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, dataset: OfflineDataset, observation_space: gym.Space | None = None,
                 action_space: gym.Space | None = None):
        super().__init__()
        # a loaded model keeps the spaces it was made with (e.g. an env's float64 Box): use those when given
        self.observation_space = observation_space or dataset.observation_space
        self.action_space = action_space or dataset.action_space
        self._first_obs = dataset.observations[0].copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self._first_obs.copy(), {}

    def step(self, action: np.ndarray) -> Any:
        raise RuntimeError("TD3BC is offline: it never steps an env. Pass an env id or env to evaluate the policy.")


class TD3BC(TD3):
    """
    TD3+BC: TD3 with a behaviour-cloning term in the actor loss, trained only from an offline dataset.

    Paper: "A Minimalist Approach to Offline Reinforcement Learning", Fujimoto & Gu, NeurIPS 2021,
    https://arxiv.org/abs/2106.06860. Original implementation: https://github.com/sfujim/TD3_BC

    The actor minimises ``-lambda * Q(s, pi(s)).mean() + (pi(s) - a)^2.mean()`` with
    ``lambda = alpha / mean|Q(s, pi(s))|`` (detached); the critics are TD3's. States are normalised
    with the dataset's mean and std inside the policy. ``learn(total_timesteps)`` counts gradient
    steps and never steps the env.

    :param policy: the policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: an env id, an env, or None (the spaces then come from the dataset); used only for
        its spaces and for evaluation, never stepped during ``learn``
    :param dataset: an ``OfflineDataset``, a dataset file or a dataset id (see ``load_dataset``);
        may also be given as ``replay_buffer_kwargs=dict(dataset=...)``
    :param learning_rate: learning rate for Adam (actor and critics), constant or a schedule
    :param batch_size: minibatch size of each gradient step
    :param tau: soft update coefficient of the target networks ("Polyak update", between 0 and 1)
    :param gamma: discount factor
    :param alpha: TD3+BC's weight of the Q term against behaviour cloning
    :param policy_delay: the actor and the targets are updated every ``policy_delay`` critic updates
    :param target_policy_noise: std of the Gaussian noise added to the target policy's actions
    :param target_noise_clip: limit of the absolute value of the target policy noise
    :param normalize_observations: normalise states with the dataset's mean and std inside the policy
        (when no ``features_extractor_class`` is given in ``policy_kwargs``)
    :param observation_eps: added to the std of the states, as TD3+BC does (and of the features with
        ``normalize_features``)
    :param normalize_features: with a frozen pretrained ``BisimEncoder`` (``pretrain`` or a ``pretrained`` file),
        normalise its features with their mean and std over the dataset's states (plus ``observation_eps``), as
        TD3+BC normalises raw states: the statistics are computed once, when the encoder is frozen in, and kept in
        the encoders (saved with the model). Off by default, as in the authors' pipeline (raw features). MICo's
        features are a large common offset with little spread, and TD3+BC on them fails where it works on the
        normalised ones (README, "findings"). The diagnostics callbacks measure phi before the normalisation
    :param reward_scaling: the rewards TD3+BC learns from: None (the raw rewards, default), ``"minmax"``
        (``(r - min) / (max - min)`` over the dataset, the bisimulation objective's RS) or ``"standardize"`` (zero
        mean, unit std). The paper's Algorithm 1 (stage 3) and the authors' shared buffer train TD3+BC on the
        normalised rewards of the bisimulation objective (``"minmax"``); None keeps the comparison with the raw TD3BC
        baseline free of that confound. A normalised copy is made in the buffer; the dataset's rewards never change
    :param pretrain: the paper's pipeline in one model: keyword arguments of ``pretrain_encoder`` (e.g.
        ``dict(objective="simsr", expectile=0.6, steps=100_000)``); a ``BisimEncoder`` is then pretrained on the
        dataset at the start of the first ``learn`` and frozen in the actor, the critic and their targets
    :param cache_features: with a frozen ``BisimEncoder`` (pretrained or given), encode the dataset once and train
        on the cached features instead of re-encoding every batch (same result, faster; costs
        ``2 * N * features_dim`` floats of memory)
    :param compile: ``torch.compile`` the losses of the update (their forward and backward): True, or a dict of
        ``torch.compile`` keyword arguments; on CUDA the default mode is ``"reduce-overhead"`` (CUDA graphs). The
        first steps then take the compilation time; off by default
    :param replay_buffer_class: the buffer class (default ``OfflineReplayBuffer``)
    :param replay_buffer_kwargs: keyword arguments of the buffer (``dataset`` may be given here;
        ``device_sampling=True`` samples on the device even on the CPU, see ``OfflineReplayBuffer``: the batches and
        the target-policy noise then come from the buffer's generator, seeded from ``seed``, which is what
        :func:`~sb3_bisim.train_seeds` reproduces per agent)
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments of the policy (default ``net_arch=[256, 256]`` and, unless an
        ``optimizer_class`` is given, ``optimizer_kwargs=dict(fused=True)``: Adam's fused kernel)
    :param verbose: verbosity level: 0 no output, 1 info messages, 2 debug messages
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...) on which the code should be run ("auto": GPU if possible)
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: TD3Policy
    replay_buffer: OfflineReplayBuffer
    #: the ``train/*`` keys ``train`` logs, by group of values added together (see ``_PendingMeans``); the group
    #: "critic" holds one entry per gradient step, "actor" one per actor update (every ``policy_delay`` steps)
    train_log_keys: ClassVar[dict[str, tuple[str, ...]]] = {
        "critic": ("train/critic_loss",),
        "actor": ("train/actor_loss", "train/bc_loss", "train/q_mean", "train/lambda"),
    }

    def __init__(
        self,
        policy: str | type[TD3Policy],
        env: GymEnv | str | None,
        dataset: OfflineDataset | str | os.PathLike | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        alpha: float = 2.5,
        policy_delay: int = 2,
        target_policy_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        normalize_observations: bool = True,
        observation_eps: float = 1e-3,
        normalize_features: bool = False,
        reward_scaling: str | None = None,
        pretrain: dict[str, Any] | None = None,
        cache_features: bool = True,
        compile: bool | dict[str, Any] = False,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        replay_buffer_kwargs = dict(replay_buffer_kwargs or {})
        # The dataset is held by the model (never pickled into the saved zip), not by the buffer kwargs.
        dataset = dataset if dataset is not None else replay_buffer_kwargs.pop("dataset", None)
        self.dataset = as_dataset(dataset) if dataset is not None else None
        if self.dataset is None and _init_setup_model:
            raise ValueError("TD3BC needs an offline dataset: pass dataset=... (an OfflineDataset, a file or a dataset id)")
        if env is None and self.dataset is not None:
            env = DatasetSpacesEnv(self.dataset)
        policy_kwargs = dict(policy_kwargs or {})
        policy_kwargs.setdefault("net_arch", [256, 256])
        if "optimizer_class" not in policy_kwargs:
            # fused Adam: the same update as torch's default Adam, about twice as fast on CPU
            policy_kwargs.setdefault("optimizer_kwargs", {"fused": True})
        if reward_scaling not in REWARD_SCALINGS:
            raise ValueError(f"TD3BC: reward_scaling: expected one of {REWARD_SCALINGS}, got {reward_scaling!r}")
        _check_settings(learning_rate=learning_rate, batch_size=batch_size, tau=tau, gamma=gamma, alpha=alpha,
                        policy_delay=policy_delay, target_policy_noise=target_policy_noise,
                        target_noise_clip=target_noise_clip, observation_eps=observation_eps)
        self.alpha = alpha
        self.reward_scaling = reward_scaling
        self.normalize_observations = normalize_observations
        self.normalize_features = bool(normalize_features)
        self.observation_eps = observation_eps
        self.pretrain = dict(pretrain) if pretrain is not None else None
        self.cache_features = cache_features
        self.compile = compile
        # train/* values of the steps since the logger was last read, as tensors (see the ``logger`` property)
        self._train_logs = _PendingMeans(self.train_log_keys)
        self._update_fns: dict[bool, tuple[Any, Any, Any]] = {}
        # True once the extractors hold pretrained, frozen weights (pretrain step run, or a pretrained file given);
        # saved with the model, so that TD3BC.load freezes them again
        self._pretrained = False
        self._feature_buffer: OfflineReplayBuffer | None = None
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            buffer_size=len(self.dataset) if self.dataset is not None else 1,
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            replay_buffer_class=replay_buffer_class or OfflineReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            target_noise_clip=target_noise_clip,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if self.dataset is not None:
            self.dataset = as_dataset(self.dataset)
            if getattr(self, "observation_space", None) is not None:
                self.dataset.check_env(self)  # the model's spaces are the env's
            if "features_extractor_class" not in self.policy_kwargs:
                mean, std = self.dataset.observation_stats(self.observation_eps)
                if self.pretrain is not None:
                    # the encoder to pretrain: the dataset's statistics inside, its layers from pretrain's encoder_kwargs
                    kwargs = dict(self.pretrain.get("encoder_kwargs") or {})
                    kwargs.update(obs_mean=mean.tolist(), obs_std=std.tolist())
                    self.policy_kwargs["features_extractor_class"] = BisimEncoder
                    self.policy_kwargs["features_extractor_kwargs"] = kwargs
                elif self.normalize_observations:
                    self.policy_kwargs["features_extractor_class"] = NormalizedFlattenExtractor
                    self.policy_kwargs["features_extractor_kwargs"] = dict(mean=mean.tolist(), std=std.tolist())
        super()._setup_model()
        extractor_kwargs = self.policy_kwargs.get("features_extractor_kwargs") or {}
        encoder = self.actor.features_extractor
        if isinstance(encoder, BaseEncoder) and extractor_kwargs.get("pretrained") and encoder.frozen:
            # The saved model must not depend on the encoder file: keep its architecture in the policy kwargs
            # (the weights are in the policy's state_dict) and re-freeze from the flag below at load.
            self.policy_kwargs["features_extractor_kwargs"] = encoder.architecture_kwargs()
            self._pretrained = True
        elif self._pretrained:  # TD3BC.load of a frozen-encoder model: SB3 keeps no requires_grad
            self._freeze_extractors()
        if self.normalize_features:
            self._check_feature_normalization()
            if self._pretrained:
                self._normalize_features()
        self._gather_polyak_params()
        self._train_logs = _PendingMeans(self.train_log_keys)
        self._update_fns = {}
        if isinstance(self.replay_buffer, OfflineReplayBuffer):
            self.replay_buffer.seed_sampler(self.seed)
        if self.dataset is not None:
            self.set_dataset(self.dataset)

    @property
    def logger(self) -> Logger:
        """The logger, holding every ``train/*`` value recorded so far.

        ``train`` keeps its per-step values on the device and writes them into the logger (one host sync) only when
        the logger is read: at each dump, or when a callback or a checkpoint reads it. The logged means are those of
        recording each value at its step.
        """
        pending = self.__dict__.get("_train_logs")
        if pending is not None and pending:
            self._raise_if_diverged(pending)
            pending.flush(self._logger)
        return self._logger

    def _raise_if_diverged(self, pending: _PendingMeans) -> None:
        """``TrainingDivergedError`` naming the first gradient step whose pending loss is NaN or infinite (the
        pending values are then dropped)."""
        bad = pending.first_non_finite()
        if bad is None:
            return
        pending.clear()
        group, key, row, rows = bad
        if group == "actor":  # one entry per actor update, every policy_delay steps
            last = self._n_updates - self._n_updates % self.policy_delay
            step = last - (rows - 1 - row) * self.policy_delay
        else:  # one entry per gradient step
            step = self._n_updates - rows + row + 1
        raise TrainingDivergedError(f"{type(self).__name__}: training diverged: {key} is NaN or infinite at "
                                    f"gradient step {step}; the model is not saved (the last checkpoint, if any, is "
                                    "from before it). Check the dataset and the encoder, or lower the learning rate")

    def check_finite(self) -> None:
        """Raise :class:`~sb3_bisim.errors.TrainingDivergedError` when a loss since the last log, or a weight of the
        policy, is NaN or infinite (``learn`` calls it at its end; call it before saving a checkpoint)."""
        pending = self.__dict__.get("_train_logs")
        if pending:
            self._raise_if_diverged(pending)
        for name, tensor in self.policy.state_dict().items():
            if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
                raise TrainingDivergedError(f"{type(self).__name__}: the policy's {name!r} holds NaN or infinity "
                                            f"after {self._n_updates} gradient steps; the model is not saved")

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        # SB3's, on the logger itself: reading ``self.logger`` every step would sync the device every step
        lr = self.lr_schedule(self._current_progress_remaining)
        self._logger.record("train/learning_rate", lr)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            update_learning_rate(optimizer, lr)

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding of the global generators and the spaces, plus the buffer's sampling generator."""
        super().set_random_seed(seed)
        if seed is not None and isinstance(getattr(self, "replay_buffer", None), OfflineReplayBuffer):
            self.replay_buffer.seed_sampler(seed)

    def sampler_state(self) -> list[int] | None:
        """The state of the buffer's device-sampling generator (None without device sampling), for exact resume."""
        return self.replay_buffer.sampler_state() if isinstance(self.replay_buffer, OfflineReplayBuffer) else None

    def set_sampler_state(self, state: list[int] | None) -> None:
        """Restore what :meth:`sampler_state` returned (the cached-feature buffer shares the generator)."""
        if isinstance(self.replay_buffer, OfflineReplayBuffer):
            self.replay_buffer.set_sampler_state(state)

    def _gather_polyak_params(self) -> None:
        # Target-network pairs, gathered once: the soft update is one fused call per step.
        self._online_params = [*self.critic.parameters(), *self.actor.parameters()]
        self._target_params = [*self.critic_target.parameters(), *self.actor_target.parameters()]

    def _extractors(self) -> list[th.nn.Module]:
        return [self.actor.features_extractor, self.critic.features_extractor,
                self.actor_target.features_extractor, self.critic_target.features_extractor]

    def _freeze_extractors(self) -> None:
        """Freeze the four encoders and rebuild the optimisers over what is left to train."""
        for extractor in self._extractors():
            extractor.freeze()
        for net in (self.actor, self.critic):
            net.optimizer = self.policy.optimizer_class(net.parameters(), lr=self.lr_schedule(1),
                                                        **self.policy.optimizer_kwargs)
        self._gather_polyak_params()

    def _run_pretraining(self, progress_bar: bool) -> None:
        """The paper's Algorithm 1, steps 1-2: pretrain the encoder on the dataset, then freeze it everywhere."""
        assert self.dataset is not None and self.pretrain is not None
        settings = dict(self.pretrain)
        extractor_kwargs = dict(self.policy_kwargs.get("features_extractor_kwargs") or {})
        extractor_kwargs.pop("pretrained", None)
        extractor_kwargs.pop("frozen", None)
        settings["encoder_kwargs"] = extractor_kwargs
        settings.setdefault("seed", self.seed if self.seed is not None else 0)
        settings.setdefault("device", self.device)
        settings.setdefault("progress_bar", progress_bar)
        settings.setdefault("verbose", self.verbose)
        log_dir = self.logger.get_dir()
        if log_dir is not None and "logger" not in settings and "log_dir" not in settings:
            settings["log_dir"] = os.path.join(log_dir, "pretrain")
        encoder = pretrain_encoder(self.dataset, **settings)
        state = encoder.state_dict()
        for extractor in self._extractors():
            extractor.load_state_dict(state)
            extractor.metadata = dict(encoder.metadata)
            extractor.target_state_dict = encoder.target_state_dict
        self._freeze_extractors()
        self._pretrained = True
        self._feature_buffer = None
        if self.normalize_features:
            self._normalize_features()

    def _check_feature_normalization(self) -> None:
        """``normalize_features`` needs a pretrained, frozen ``BisimEncoder`` (or one to pretrain)."""
        encoder = self.actor.features_extractor
        if not isinstance(encoder, BaseEncoder) or (self.pretrain is None and not self._pretrained):
            raise ValueError(f"{type(self).__name__}: normalize_features=True normalises the features of a frozen "
                             "pretrained BisimEncoder: pass pretrain=dict(...) or policy_kwargs=dict("
                             "features_extractor_class=BisimEncoder, features_extractor_kwargs=dict(pretrained=path)); "
                             f"the features extractor is a {type(encoder).__name__} that is not (raw states are "
                             "normalised by normalize_observations)")

    def _normalize_features(self) -> None:
        """Give the four frozen encoders the features' mean and std over the dataset's states (once: a loaded model
        keeps its own), and keep them in the policy kwargs so that a saved model rebuilds them."""
        encoder = self.actor.features_extractor
        assert isinstance(encoder, BaseEncoder)
        if encoder.feature_normalizer is None:
            if self.dataset is None:
                raise ValueError(f"{type(self).__name__}: normalize_features needs the dataset to compute the features' "
                                 "statistics: pass dataset=...")
            mean, std = encoder.feature_statistics(self.dataset.observations, eps=self.observation_eps)
            for extractor in self._extractors():
                extractor.set_feature_normalization(mean, std)  # type: ignore[operator]
            self._feature_buffer = None
        kwargs = dict(self.policy_kwargs.get("features_extractor_kwargs") or {})
        kwargs.update(feature_mean=encoder.config["feature_mean"], feature_std=encoder.config["feature_std"])
        self.policy_kwargs["features_extractor_kwargs"] = kwargs

    def _frozen_encoder(self) -> BisimEncoder | None:
        """The actor's encoder when all four extractors are the same frozen ``BisimEncoder`` (so features can be cached)."""
        extractors = self._extractors()
        if not all(isinstance(e, BaseEncoder) and e.frozen for e in extractors):
            return None
        reference = extractors[0].state_dict()
        for other in extractors[1:]:
            state = other.state_dict()
            if state.keys() != reference.keys() or not all(th.equal(state[k], reference[k]) for k in reference):
                return None
        return extractors[0]  # type: ignore[return-value]

    def _build_feature_cache(self) -> None:
        """Encode the dataset's states once with the frozen encoder (the authors' code re-encodes every batch)."""
        encoder = self._frozen_encoder()
        if not self.cache_features or encoder is None or self.dataset is None:
            self._feature_buffer = None
            return

        def encode(states: np.ndarray) -> np.ndarray:
            out = np.empty((len(states), encoder.features_dim), dtype=np.float32)
            with th.no_grad():
                for start in range(0, len(states), 65536):
                    chunk = th.as_tensor(states[start:start + 65536], device=self.device)
                    out[start:start + 65536] = encoder(chunk).cpu().numpy()
            return out

        data = self.dataset
        features = OfflineDataset(observations=encode(data.observations), actions=data.actions,
                                  rewards=self._training_rewards(data),
                                  next_observations=encode(data.next_observations), terminals=data.terminals,
                                  timeouts=data.timeouts, action_low=data.action_low, action_high=data.action_high,
                                  source=f"{data.source} (encoded)")
        sampling = self.replay_buffer if isinstance(self.replay_buffer, OfflineReplayBuffer) else None
        # the same sampling (and the same generator, so one stream) as the model's buffer
        buffer = OfflineReplayBuffer(1, features.observation_space, self.action_space, device=self.device,
                                     device_sampling=sampling is not None and sampling.device_sampling,
                                     generator=sampling.generator if sampling is not None else None)
        buffer.load_dataset(features)
        self._feature_buffer = buffer

    def set_dataset(self, dataset: OfflineDataset | str | os.PathLike) -> None:
        """Use ``dataset`` for training from now on (e.g. after ``TD3BC.load``); the policy is unchanged."""
        self.dataset = as_dataset(dataset)
        self.replay_buffer.load_dataset(self.dataset)
        if self.reward_scaling is not None:
            # the buffer's own copy: the dataset (which the buffer otherwise views in place) keeps its raw rewards
            self.replay_buffer.rewards = self._training_rewards(self.dataset).reshape(-1, 1)
        self.buffer_size = len(self.dataset)
        self._feature_buffer = None  # rebuilt from the new dataset at the next learn
        if self.env is None:
            placeholder = DatasetSpacesEnv(self.dataset, getattr(self, "observation_space", None),
                                           getattr(self, "action_space", None))
            self.set_env(placeholder)  # type: ignore[arg-type]

    def _training_rewards(self, dataset: OfflineDataset) -> np.ndarray:
        """The rewards TD3+BC learns from: the dataset's own array, or a normalised copy (``reward_scaling``)."""
        if self.reward_scaling is None:
            return dataset.rewards
        # the bisimulation objective's statistics, so that "minmax" here is exactly its RS normalisation
        stats = BisimObjective.for_rewards(dataset.rewards, reward_scaling=self.reward_scaling, source=dataset.source)
        return ((dataset.rewards - stats.reward_shift) / stats.reward_divisor).astype(np.float32)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if self._feature_buffer is None:
            self._build_feature_cache()
        return result

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        # the pretraining step runs here, once SB3 has set up the logger and before the callbacks are initialised:
        # the callbacks then see the pretrained, frozen encoder (its objective, EMA target, feature normalisation)
        if self.pretrain is not None and not self._pretrained:
            self._run_pretraining(progress_bar)
        return super()._init_callback(callback, progress_bar)

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """Offline: collect nothing. One timestep is one gradient step; callbacks see it as a step."""
        self.num_timesteps += 1
        callback.update_locals(locals())
        if not callback.on_step():
            return RolloutReturn(0, 0, continue_training=False)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
            self.dump_logs()
        return RolloutReturn(1, 0, continue_training=True)

    def _update_functions(self, cached: bool) -> tuple[Any, Any, Any]:
        """``(critic_loss, actor_loss, keep)`` of the update (compiled when ``self.compile``), made once per layout.

        With cached features the batch holds phi(s), phi(s'): the networks' heads are used without their encoder.
        ``keep`` makes a logged value safe to hold past the next step (CUDA graphs reuse their output memory).
        """
        if cached in self._update_fns:
            return self._update_fns[cached]
        actor = self.actor.mu if cached else self.actor
        actor_target = self.actor_target.mu if cached else self.actor_target
        critic, q1 = _heads(self.critic) if cached else (self.critic, self.critic.q1_forward)
        critic_target = _heads(self.critic_target)[0] if cached else self.critic_target

        def critic_loss_fn(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor, dones: th.Tensor,
                           rewards: th.Tensor, noise: th.Tensor) -> th.Tensor:
            with th.no_grad():
                # Target policy smoothing: clipped Gaussian noise on the target actor's action
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (actor_target(next_obs) + noise).clamp(-1, 1)
                next_q_values = th.cat(critic_target(next_obs, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                target_q_values = rewards + (1 - dones) * self.gamma * next_q_values
            current_q_values = critic(obs, actions)
            return sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)

        def actor_loss_fn(obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            pi = actor(obs)
            q = q1(obs, pi)
            lmbda = self.alpha / q.abs().mean().detach()  # TD3+BC: lambda = alpha / mean|Q|
            bc_loss = F.mse_loss(pi, actions)
            q_mean = q.mean()
            actor_loss = -lmbda * q_mean + bc_loss
            return actor_loss, th.stack((actor_loss, bc_loss, q_mean, lmbda)).detach()  # the order of train_log_keys

        keep: Any = th.Tensor.detach
        if self.compile:
            options = compile_options(self.compile, self.device)
            critic_loss_fn, actor_loss_fn = th.compile(critic_loss_fn, **options), th.compile(actor_loss_fn, **options)
            if options.get("mode") in CUDA_GRAPH_MODES and self.device.type == "cuda":
                keep = _detached_copy
        self._update_fns[cached] = (critic_loss_fn, actor_loss_fn, keep)
        return self._update_fns[cached]

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        # Switch to train mode (this affects batch norm / dropout); a no-op walk of all modules otherwise
        if not self.policy.training:
            self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        cached = self._feature_buffer is not None
        buffer = self._feature_buffer if cached else self.replay_buffer
        critic_loss_fn, actor_loss_fn, keep = self._update_functions(cached)
        # with device sampling the noise comes from the sampler's generator too (None: torch's global one)
        generator = getattr(buffer, "generator", None)
        logs = self._train_logs

        for _ in range(gradient_steps):
            self._n_updates += 1
            data = buffer.sample(batch_size, env=self._vec_normalize_env)
            with th.no_grad():
                noise = th.empty_like(data.actions).normal_(0, self.target_policy_noise, generator=generator)
            critic_loss = critic_loss_fn(data.observations, data.actions, data.next_observations, data.dones,
                                         data.rewards, noise)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            logs.add("critic", keep(critic_loss))  # no .item(): read when the logger is (see ``logger``)

            if self._n_updates % self.policy_delay == 0:
                actor_loss, stats = actor_loss_fn(data.observations, data.actions)
                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()

                with th.no_grad():  # Polyak update, target <- (1 - tau) target + tau online, fused
                    th._foreach_lerp_(self._target_params, self._online_params, self.tau)
                # Copy running stats, see SB3 GH issue #996
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)
                logs.add("actor", keep(stats))

        self._logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def learn(
        self: SelfTD3BC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "TD3BC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTD3BC:
        """Run ``total_timesteps`` gradient steps on the dataset (no env steps).

        :param total_timesteps: number of gradient steps
        :param callback: callback(s) called at every gradient step
        :param log_interval: dump the logs every ``log_interval`` gradient steps
        :param tb_log_name: name of the run for tensorboard
        :param reset_num_timesteps: whether to reset the step counter
        :param progress_bar: display a progress bar (tqdm and rich)
        """
        if self.dataset is None:
            raise RuntimeError("TD3BC has no dataset to learn from: call model.set_dataset(dataset) after TD3BC.load")
        super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
        self.check_finite()  # a run never ends quietly with NaN weights
        return self

    def save(self, path: str | os.PathLike | Any, exclude: Iterable[str] | None = None,
             include: Iterable[str] | None = None) -> None:
        """SB3's ``save``, plus a JSON description of the entries SB3 pickles, so that :meth:`load` runs no pickle.

        The zip is SB3's (SB3 and rl_zoo3 read it as usual) with one more entry, ``sb3_bisim_safe_data.json``
        (see :mod:`sb3_bisim.safe_load`): the description of each pickled entry, and the sha256 of every attribute
        saved, with which :meth:`load` finds an attribute edited after saving. A path is written atomically (a
        temporary file renamed into place) and, as SB3 does, gets the ``.zip`` suffix when it has none. The
        pretraining settings are saved without their callbacks and logger (not picklable, and tied to this process).

        :param path: file or file-like object to save to
        :param exclude: names of parameters that should be excluded in addition to the default ones
        :param include: names of parameters that might be excluded but should be included anyway
        """
        pretrain = self.pretrain
        if isinstance(pretrain, dict):
            self.pretrain = {k: v for k, v in pretrain.items() if k not in _PROCESS_BOUND_PRETRAIN_KEYS}
        try:
            buffer = io.BytesIO()
            super().save(buffer, exclude, include)
            content, undescribed = add_safe_description(buffer.getvalue(), self.__dict__, self.policy_aliases)
        finally:
            self.pretrain = pretrain
        if undescribed:
            entries = ", ".join(f"'{key}' ({why})" for key, why in undescribed.items())
            warnings.warn(f"TD3BC.save: {entries} saved as pickles only, which TD3BC.load refuses unless "
                          "allow_pickle=True", stacklevel=2)
        if isinstance(path, str | os.PathLike):
            target = pathlib.Path(path)
            if target.suffix == "":
                target = target.with_name(f"{target.name}.zip")  # SB3's rule, so that load(path) finds it
            write_file_atomically(target, lambda tmp: tmp.write_bytes(content))
        else:
            path.write(content)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfTD3BC],
        path: str | os.PathLike | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = False,
        **kwargs: Any,
    ) -> SelfTD3BC:
        """Load a model saved by :meth:`save`, without running code from the file unless ``allow_pickle``.

        SB3 keeps some attributes (the spaces, the policy class and kwargs, the schedules) as pickles, and
        unpickling runs whatever code the file says. Here they are rebuilt from the JSON description that
        :meth:`save` writes beside them, naming only allowlisted classes; SB3's pickles are never loaded. A zip
        without that description (plain SB3, rl_zoo3's own algorithms), with a pickled entry it does not describe,
        or edited after saving, is refused with ``UnsafeFileError`` unless ``allow_pickle=True``. Every attribute of
        the file must be one :meth:`save` writes, of its type and range, and agree with what save wrote; the file's
        settings that start work at ``learn`` (``compile``, ``tensorboard_log``, the ``log_dir`` and
        ``checkpoint_path`` of ``pretrain``) are left off unless given to ``load``.

        :param path: the zip (or a file-like object); ``.zip`` may be left out
        :param env: the env to evaluate with (only its spaces are checked; ``learn`` never steps it)
        :param device: device on which the policy should be loaded
        :param custom_objects: SB3's replacements of saved attributes by name (they need no description)
        :param print_system_info: print the system info of the saved model and of this one
        :param force_reset: force a reset of the env before training (SB3)
        :param allow_pickle: load as SB3 does, unpickling the file's pickles: only for files you trust
        :param kwargs: attributes to set on the loaded model (e.g. ``dataset=...``, ``compile=...``)
        :raises UnsafeFileError: the file would run code when loaded, and ``allow_pickle`` is False
        :raises ModelFileError: the file is not an SB3 model zip, or an attribute of it is not one :meth:`save`
            writes, of its type and range, or was edited after saving
        """
        if allow_pickle:
            return super().load(path, env=env, device=device, custom_objects=custom_objects,
                                print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        content, source = read_model_zip(path)
        # the bytes checked are the bytes loaded: SB3 then finds a replacement for every pickled entry, and every
        # attribute it sets is one save writes, checked before SB3 builds anything from them
        safe = safe_custom_objects(content, source, cls.policy_aliases, custom_objects, fields=cls._saved_fields,
                                   owner=f"{cls.__name__}.save", required=_REQUIRED_FIELDS)
        model = super().load(io.BytesIO(content), env=env, device=device, custom_objects=safe,
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        _leave_file_work_off(model, {*(custom_objects or {}), *kwargs}, source)
        return model

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dataset", "_feature_buffer", "_online_params", "_target_params",
                "_train_logs", "_update_fns"]

    @classmethod
    def _saved_fields(cls, values: Mapping[str, Any]) -> dict[str, Expect]:
        """What each attribute :meth:`save` writes may hold, given the file's attributes (checked by :meth:`load`).

        :param values: the file's attributes (the policy and buffer kwargs are checked against the file's classes)
        """
        return {**sb3_fields(cls.policy_aliases.values(), values), **td3bc_fields(),
                **encoder_fields(pretrain_encoder, BisimEncoder, values)}


#: ``torch.compile`` modes that capture CUDA graphs (their outputs are overwritten by the next replay)
CUDA_GRAPH_MODES = ("reduce-overhead", "max-autotune")


#: the numeric settings of TD3BC and their ranges (keyword arguments of :func:`~sb3_bisim.checks.check_number`)
_SETTING_RANGES: dict[str, dict[str, Any]] = {
    "learning_rate": dict(low=0.0),
    "batch_size": dict(low=1, integer=True),
    "tau": dict(low=0.0, high=1.0),
    "gamma": dict(low=0.0, high=1.0),
    "alpha": dict(low=0.0),
    "policy_delay": dict(low=1, integer=True),
    "target_policy_noise": dict(low=0.0),
    "target_noise_clip": dict(low=0.0),
    "observation_eps": dict(low=0.0, low_open=True),
}


def _check_settings(**settings: Any) -> None:
    """Each numeric setting is a finite number in its range (a learning-rate schedule is not checked here)."""
    for name, value in settings.items():
        if name == "learning_rate" and callable(value):
            continue
        check_number(f"TD3BC: {name}", value, **_SETTING_RANGES[name])


def compile_options(compile: bool | dict[str, Any], device: th.device) -> dict[str, Any]:
    """The ``torch.compile`` keyword arguments of ``compile=``: on CUDA ``mode="reduce-overhead"`` unless given."""
    options = dict(compile) if isinstance(compile, dict) else {}
    if device.type == "cuda":
        options.setdefault("mode", "reduce-overhead")
    return options


def _detached_copy(tensor: th.Tensor) -> th.Tensor:
    return tensor.detach().clone()


class _PendingMeans:
    """Values recorded at every step, kept as tensors until the logger is read, then recorded there in order.

    Holding them costs no host sync per step; at the flush one ``tolist`` per group brings them all to the host and
    ``Logger.record_mean`` takes them one by one, so the logged means are exactly those of ``.item()`` at each step.
    Every ``chunk`` steps the pending 0-d tensors are stacked into one (a device-side op), so memory stays small.

    :param keys: the logger keys of each group; a value added to a group holds one entry per key
    :param chunk: pending values per group before they are stacked
    """

    def __init__(self, keys: dict[str, tuple[str, ...]], chunk: int = 1024):
        self.keys, self.chunk = keys, chunk
        self._recent: dict[str, list[th.Tensor]] = {group: [] for group in keys}
        self._chunks: dict[str, list[th.Tensor]] = {group: [] for group in keys}

    def __bool__(self) -> bool:
        return any(self._recent.values()) or any(self._chunks.values())

    def add(self, group: str, value: th.Tensor) -> None:
        recent = self._recent[group]
        recent.append(value)
        if len(recent) >= self.chunk:
            self._chunks[group].append(th.stack(recent))
            recent.clear()

    def clear(self) -> None:
        """Drop the pending values."""
        for group in self.keys:
            self._chunks[group], self._recent[group] = [], []

    def first_non_finite(self) -> tuple[str, str, int, int] | None:
        """``(group, key, row, rows)`` of the first pending entry holding NaN or infinity (``key`` its first such
        value's, of ``rows`` pending in that group), or None; the values stay pending."""
        for group, names in self.keys.items():
            parts = self._chunks[group] + ([th.stack(self._recent[group])] if self._recent[group] else [])
            if not parts:
                continue
            finite = th.isfinite(th.cat(parts).reshape(-1, len(names)))
            if not bool(finite.all()):
                row = int(th.nonzero(~finite.all(dim=1))[0, 0])
                return group, names[int(th.nonzero(~finite[row])[0, 0])], row, len(finite)
        return None

    def flush(self, logger: Logger) -> None:
        """Record the pending values into ``logger`` with ``record_mean``, in the order they were added."""
        for group, names in self.keys.items():
            parts = self._chunks[group] + ([th.stack(self._recent[group])] if self._recent[group] else [])
            self._chunks[group], self._recent[group] = [], []
            if not parts:
                continue
            for row in th.cat(parts).reshape(-1, len(names)).tolist():
                for name, value in zip(names, row):
                    logger.record_mean(name, value)


def _heads(critic: Any) -> tuple[Any, Any]:
    """The critic's forward and q1_forward on (features, actions), skipping its features extractor."""

    def forward(features: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        inputs = th.cat([features, actions], dim=1)
        return tuple(q_net(inputs) for q_net in critic.q_networks)

    def q1_forward(features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return critic.q_networks[0](th.cat([features, actions], dim=1))

    return forward, q1_forward


# ---------------------------------------------------------------------------------------------------------------------
# what TD3BC.load accepts of a file: the attributes save writes, each of its type and range

#: attributes SB3's ``load`` cannot do without
_REQUIRED_FIELDS = ("policy_class", "observation_space", "action_space")
#: ``pretrain`` settings naming paths that pretraining writes: never taken from a loaded file
_FILE_PATH_PRETRAIN_KEYS = ("log_dir", "checkpoint_path")
#: the replay buffer's keyword arguments a file may hold (its dataset is never one: it is the model's)
_BUFFER_KWARGS = dict(handle_timeout_termination=FLAG, device_sampling=NONE | FLAG, n_step=number(1, integer=True),
                      gamma=number(0.0, 1.0))
#: ``compile`` as a dict: keyword arguments of ``torch.compile`` (read once: its signature, not a patched one's)
_COMPILE_SETTINGS = keywords_of(th.compile, plain(), exclude=("model",))


def _parameter_default(function: Any, name: str, fallback: Any) -> Any:
    default = inspect.signature(function).parameters.get(name)
    return fallback if default is None or default.default is default.empty else default.default


def _policy_kwargs_expect(policy_class: Any) -> Expect:
    """SB3's TD3 policy keyword arguments; the extractor's and optimizer's checked against their classes."""
    policy_class = policy_class if isinstance(policy_class, type) and issubclass(policy_class, TD3Policy) else TD3Policy
    widths = sequence_of(number(1, integer=True))
    activation = class_among(activation_classes().values(), "a torch.nn activation class")
    values = plain(arrays=True, classes=activation_classes().values())
    table = dict(net_arch=widths | mapping(dict(pi=widths, qf=widths)), activation_fn=activation,
                 features_extractor_class=subclass_of(BaseFeaturesExtractor, "a features extractor class"),
                 features_extractor_kwargs=NONE | mapping(values=values), normalize_images=FLAG,
                 optimizer_class=subclass_of(th.optim.Optimizer, "a torch optimizer class"),
                 optimizer_kwargs=NONE | mapping(values=plain()), n_critics=number(1, integer=True),
                 share_features_extractor=FLAG)
    table = {k: v for k, v in table.items() if k in inspect.signature(policy_class).parameters}

    def inner(kwargs: dict[str, Any], name: str) -> None:
        mapping(table)(kwargs, name)
        extractor = kwargs.get("features_extractor_class") or _parameter_default(
            policy_class, "features_extractor_class", BaseFeaturesExtractor)
        optimizer = kwargs.get("optimizer_class") or _parameter_default(policy_class, "optimizer_class", th.optim.Adam)
        keywords_of(extractor, values, exclude=("self", "observation_space"))(
            kwargs.get("features_extractor_kwargs") or {}, f"{name}.features_extractor_kwargs")
        keywords_of(optimizer, plain(), exclude=("self", "params", "lr"))(
            kwargs.get("optimizer_kwargs") or {}, f"{name}.optimizer_kwargs")

    return Expect("a dict of policy keyword arguments", lambda v: type(v) is dict, inner)


def _buffer_kwargs_expect(buffer_class: Any) -> Expect:
    """The replay buffer's keyword arguments that the file's buffer class takes."""
    if not (isinstance(buffer_class, type) and issubclass(buffer_class, OfflineReplayBuffer)):
        return mapping(_BUFFER_KWARGS)
    accepted = inspect.signature(buffer_class).parameters
    return mapping({k: v for k, v in _BUFFER_KWARGS.items() if k in accepted})


def sb3_fields(policy_classes: Iterable[type], values: Mapping[str, Any]) -> dict[str, Expect]:
    """What each attribute of SB3's off-policy algorithms that ``TD3BC.save`` writes may hold.

    :param policy_classes: the policy classes a file may name (the algorithm's aliases)
    :param values: the file's attributes (its policy and buffer classes name the kwargs accepted)
    """
    count, positive, unit = number(0, integer=True), number(1, integer=True), number(0.0, 1.0)
    deque = NONE | Expect("a deque of plain values", lambda v: type(v) is collections.deque and plain(arrays=True).test(v))
    observations = NONE | ARRAY | mapping(values=ARRAY)
    empty = Expect("an empty list", lambda v: type(v) is list and not v)
    return dict(
        policy_class=class_among(policy_classes, "a policy class of the algorithm's aliases"), verbose=count,
        policy_kwargs=_policy_kwargs_expect(values.get("policy_class")), num_timesteps=count,
        _total_timesteps=count, _num_timesteps_at_start=count, seed=NONE | number(0, 2**32 - 1, integer=True),
        action_noise=NONE, start_time=number(0.0), learning_rate=number(0.0) | SCHEDULE, tensorboard_log=NONE | TEXT,
        _last_obs=observations, _last_episode_starts=NONE | ARRAY, _last_original_obs=observations,
        _episode_num=count, use_sde=one_of(False), sde_sample_freq=number(-1, integer=True),
        _current_progress_remaining=unit, _stats_window_size=positive, ep_info_buffer=deque,
        ep_success_buffer=deque, _n_updates=count, observation_space=BOX, action_space=BOUNDED_BOX,
        n_envs=one_of(1), buffer_size=positive, batch_size=positive, learning_starts=count, tau=unit, gamma=unit,
        gradient_steps=number(-1, integer=True), optimize_memory_usage=one_of(False),
        replay_buffer_class=subclass_of(OfflineReplayBuffer, "an offline replay buffer class"),
        replay_buffer_kwargs=_buffer_kwargs_expect(values.get("replay_buffer_class")), n_steps=positive,
        train_freq=TRAIN_FREQ | positive, use_sde_at_warmup=FLAG, policy_delay=positive,
        target_noise_clip=number(0.0), target_policy_noise=number(0.0), lr_schedule=SCHEDULE,
        actor_batch_norm_stats=empty, critic_batch_norm_stats=empty, actor_batch_norm_stats_target=empty,
        critic_batch_norm_stats_target=empty,
    )


def encoder_fields(pretrain: Callable[..., Any], encoder: type, values: Mapping[str, Any]) -> dict[str, Expect]:
    """``pretrain``, ``_pretrained`` and ``normalize_features`` in a file: settings of ``pretrain`` and flags for a
    policy on an ``encoder``, None and False for any other.

    The pretraining settings are keyword arguments of ``pretrain`` but its dataset, callbacks and logger (``save``
    writes none of them).

    :param pretrain: the pretraining function
    :param encoder: the features extractor class it pretrains
    :param values: the file's attributes (its policy kwargs name the features extractor)
    """
    policy_kwargs = values.get("policy_kwargs")
    extractor = policy_kwargs.get("features_extractor_class") if isinstance(policy_kwargs, dict) else None
    if not (isinstance(extractor, type) and issubclass(extractor, encoder)):
        why = f"(pretraining needs a {encoder.__name__}, the file's policy has {extractor!r})"
        false = Expect(f"False {why}", lambda v: v is False)
        return {"pretrain": Expect(f"None {why}", lambda v: v is None), "_pretrained": false, "normalize_features": false}
    settings = plain(classes=activation_classes().values())
    return {"pretrain": NONE | keywords_of(pretrain, settings, exclude=("dataset", *_PROCESS_BOUND_PRETRAIN_KEYS)),
            "_pretrained": FLAG, "normalize_features": FLAG}


def td3bc_fields() -> dict[str, Expect]:
    """What each attribute that TD3BC adds to SB3's may hold in a file (but its encoder's: see :func:`encoder_fields`)."""
    return dict(
        alpha=number(0.0), reward_scaling=one_of(*REWARD_SCALINGS), normalize_observations=FLAG,
        observation_eps=number(0.0), cache_features=FLAG, compile=FLAG | _COMPILE_SETTINGS,
    )


def _leave_file_work_off(model: TD3BC, asked: set[str], source: str) -> None:
    """Turn off the loaded file's settings that would start work at ``learn`` (compilation, folders), unless asked.

    :param model: the loaded model
    :param asked: the attributes the caller gave ``load`` (those are the caller's own)
    :param source: names the file in the warning
    """
    dropped = []
    if "compile" not in asked and model.compile:
        dropped.append(f"compile={model.compile!r}")
    if "tensorboard_log" not in asked and model.tensorboard_log is not None:
        dropped.append(f"tensorboard_log={model.tensorboard_log!r}")
    if "pretrain" not in asked and isinstance(model.pretrain, dict):
        paths = [k for k in _FILE_PATH_PRETRAIN_KEYS if k in model.pretrain]
        dropped += [f"pretrain[{k!r}]={model.pretrain[k]!r}" for k in paths]
        model.pretrain = {k: v for k, v in model.pretrain.items() if k not in paths}
    model.compile = model.compile if "compile" in asked else False
    model.tensorboard_log = model.tensorboard_log if "tensorboard_log" in asked else None
    if dropped:
        warnings.warn(f"{type(model).__name__}.load: {source}: {', '.join(dropped)} left off (a loaded file starts no "
                      "compilation and writes no folder): give them to load to use them", stacklevel=3)
