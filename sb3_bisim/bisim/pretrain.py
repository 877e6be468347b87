"""Pretraining of the bisimulation encoder phi on an offline dataset (the paper's Algorithm 1, steps 1-2).

:func:`pretrain_encoder` is the entry point. It builds a :class:`BisimPretrainer`, which owns the online encoder,
its EMA target, the Adam optimiser and the loop, and which plays the part of SB3's "model" for callbacks: SB3
``BaseCallback`` objects are ``init_callback``-ed with it and read ``model.logger``, ``model.num_timesteps``,
``model.encoder``, ``model.target_encoder``, ``model.dataset`` and ``model.objective`` (a :class:`BisimObjective`
holding the objective's settings), so that the same diagnostics callbacks work here and in ``TD3BC.learn``.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.logger import Logger, configure
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import get_device, polyak_update

from sb3_bisim.bisim.losses import mico_loss, simsr_loss
from sb3_bisim.buffers import as_dataset
from sb3_bisim.data.dataset import OfflineDataset
from sb3_bisim.extractors import BisimEncoder
from sb3_bisim.utils import atomic_torch_save

OBJECTIVES = ("simsr", "mico")
REWARD_SCALINGS = ("minmax", "standardize", None)

_CHECKPOINT_FORMAT = "sb3_bisim.BisimPretrainer.checkpoint"


@dataclass(frozen=True)
class BisimObjective:
    """The settings of a bisimulation objective, and the objective itself on a batch (Eq. 6 and 9).

    :param name: ``"simsr"`` (cosine distance) or ``"mico"`` (MICo's U)
    :param expectile: tau of the expectile loss (EBS: tau > 0.5)
    :param gamma: c_k, the discount of the next-state distance
    :param reward_scale: c_r, the weight of the reward distance
    :param beta: weight of MICo's angular term
    :param terminal_mask: drop the next-state term for pairs touching a terminal transition
    :param reward_scaling: how rewards are normalised before the objective: ``"minmax"``, ``"standardize"`` or None
    :param reward_shift: the normalised reward is ``(r - reward_shift) / reward_divisor``
    :param reward_divisor: see ``reward_shift``
    """

    name: str = "simsr"
    expectile: float = 0.5
    gamma: float = 0.99
    reward_scale: float = 1.0
    beta: float = 0.1
    terminal_mask: bool = False
    reward_scaling: str | None = None
    reward_shift: float = 0.0
    reward_divisor: float = 1.0

    @classmethod
    def for_rewards(
        cls,
        rewards: np.ndarray,
        name: str = "simsr",
        expectile: float = 0.5,
        reward_scaling: str | None = "minmax",
        reward_scale: float | None = None,
        gamma: float = 0.99,
        beta: float = 0.1,
        terminal_mask: bool = False,
        source: str = "<dataset>",
    ) -> BisimObjective:
        """The objective for a dataset's rewards: the normalisation statistics and the default ``reward_scale``.

        :param rewards: the dataset's raw rewards (read, never modified)
        :param reward_scale: c_r; None gives ``1 - gamma`` when rewards are normalised (RS) and 1 otherwise
        :param source: names the dataset in error messages
        """
        if name not in OBJECTIVES:
            raise ValueError(f"objective: expected one of {OBJECTIVES}, got {name!r}")
        if reward_scaling not in REWARD_SCALINGS:
            raise ValueError(f"reward_scaling: expected one of {REWARD_SCALINGS}, got {reward_scaling!r}")
        if not 0.0 <= expectile < 1.0:
            raise ValueError(f"expectile: expected a value in [0, 1), got {expectile}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma: expected a value in [0, 1), got {gamma}")
        rewards = np.asarray(rewards, dtype=np.float64)
        shift, divisor = 0.0, 1.0
        if reward_scaling == "minmax":
            shift, divisor = float(rewards.min()), float(rewards.max() - rewards.min())
        elif reward_scaling == "standardize":
            shift, divisor = float(rewards.mean()), float(rewards.std())
        if divisor <= 0.0:
            raise ValueError(f"{source}: key 'rewards': expected rewards that are not all equal to normalise them "
                             f"({reward_scaling}), got the constant {rewards[0]!r}; use reward_scaling=None")
        if reward_scale is None:
            # RS (Algorithm 1): c_r = 1 - gamma bounds the fixed point by c_r (R_max - R_min) / (1 - c_k) = 1
            reward_scale = 1.0 - gamma if reward_scaling is not None else 1.0
        return cls(name=name, expectile=float(expectile), gamma=float(gamma), reward_scale=float(reward_scale),
                   beta=float(beta), terminal_mask=bool(terminal_mask), reward_scaling=reward_scaling,
                   reward_shift=shift, reward_divisor=divisor)

    @classmethod
    def from_dict(cls, settings: dict[str, Any]) -> BisimObjective:
        """The objective saved by :meth:`to_dict` (e.g. in a pretrained encoder's metadata)."""
        fields = cls.__dataclass_fields__
        return cls(**{k: v for k, v in settings.items() if k in fields})

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def scale_rewards(self, rewards: th.Tensor) -> th.Tensor:
        """The normalised copy of ``rewards`` the objective uses (the dataset's own rewards are never changed)."""
        return (rewards - self.reward_shift) / self.reward_divisor

    def loss(
        self,
        encoder: th.nn.Module,
        target_encoder: th.nn.Module,
        observations: th.Tensor,
        next_observations: th.Tensor,
        scaled_rewards: th.Tensor,
        terminals: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor]:
        """The loss and the (B, B) residual of ``encoder`` against ``target_encoder`` on a batch.

        :param scaled_rewards: rewards already passed through :meth:`scale_rewards`
        :param terminals: (B,) bool, used only when ``terminal_mask`` is set
        :return: ``(loss, residual)`` as :func:`simsr_loss` / :func:`mico_loss` return them
        """
        z = encoder(observations)
        with th.no_grad():
            # the EMA target phi-bar gives the regression target: no gradient (Algorithm 2)
            next_z_target = target_encoder(next_observations)
            z_target = target_encoder(observations) if self.name == "mico" else None
        terminals = terminals if self.terminal_mask else None
        if self.name == "simsr":
            return simsr_loss(z, next_z_target, scaled_rewards, gamma=self.gamma, expectile=self.expectile,
                              reward_scale=self.reward_scale, terminals=terminals)
        return mico_loss(z, z_target, next_z_target, scaled_rewards, gamma=self.gamma, expectile=self.expectile,
                         reward_scale=self.reward_scale, beta=self.beta, terminals=terminals)


class _PretrainProgressBar(ProgressBarCallback):
    """SB3's progress bar, advanced by one gradient step per call (there is no env, hence no ``num_envs``)."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True


def _default_logger(log_dir: str | None, verbose: int) -> Logger:
    """SB3's logger: stdout when verbose, csv and tensorboard (if installed) when a folder is given, else silent."""
    formats = ["stdout"] if verbose >= 1 else []
    if log_dir is not None:
        formats.append("csv")
        try:
            import tensorboard  # noqa: F401

            formats.append("tensorboard")
        except ImportError:
            pass
    if not formats:
        return Logger(folder=None, output_formats=[])
    return configure(log_dir or tempfile.mkdtemp(prefix="sb3_bisim-pretrain-"), formats)


class BisimPretrainer:
    """Pretrains a :class:`BisimEncoder` with SimSR or MICo, the expectile loss (EBS) and reward scaling (RS).

    Paper: Zang et al., "Understanding and Addressing the Pitfalls of Bisimulation-based Representations in Offline
    RL", NeurIPS 2023, Algorithms 1-2. Each step samples a batch of transitions, regresses the encoder's pairwise
    distances on ``reward_scale |r_i - r_j| + gamma D(target(s'_i), target(s'_j))`` with the expectile loss and
    moves the EMA target towards the encoder. The parameters are documented in :func:`pretrain_encoder`.

    This object is the "model" of the callbacks given to :meth:`learn`: it has ``logger``, ``num_timesteps``,
    ``encoder``, ``target_encoder``, ``optimizer``, ``dataset``, ``objective`` (:class:`BisimObjective`),
    ``device`` and the tensors of the dataset on the device (``observations``, ``next_observations``,
    ``scaled_rewards``, ``terminals``).
    """

    def __init__(
        self,
        dataset: OfflineDataset | str | os.PathLike,
        objective: str = "simsr",
        expectile: float = 0.5,
        reward_scaling: str | None = "minmax",
        reward_scale: float | None = None,
        gamma: float = 0.99,
        batch_size: int = 256,
        learning_rate: float = 3e-4,
        target_update: float = 0.05,
        beta: float = 0.1,
        terminal_mask: bool = False,
        encoder_kwargs: dict[str, Any] | None = None,
        seed: int = 0,
        device: th.device | str = "auto",
        logger: Logger | None = None,
        log_dir: str | None = None,
        verbose: int = 0,
    ):
        self.dataset = dataset = as_dataset(dataset)
        self.objective = BisimObjective.for_rewards(dataset.rewards, objective, expectile, reward_scaling, reward_scale,
                                                    gamma, beta, terminal_mask, source=dataset.source)
        if batch_size <= 0 or not 0.0 < target_update <= 1.0:
            raise ValueError(f"expected batch_size > 0 and target_update in (0, 1], got {batch_size} and {target_update}")
        n_terminals = int(np.count_nonzero(dataset.terminals))
        if self.objective.name == "mico" and not terminal_mask and n_terminals:
            warnings.warn(f"{dataset.source}: MICo without terminal_mask on a dataset with {n_terminals} terminal "
                          "transitions; MICo's distance is unbounded and bootstrapping through terminal next states can "
                          "diverge (on hopper-medium-v5 the feature norm went from 9 to 3e4 in 10k steps, see "
                          "benchmarks/mico_stability.py): pass terminal_mask=True", UserWarning, stacklevel=2)
        self.batch_size = int(batch_size)
        self.learning_rate = float(learning_rate)
        self.target_update = float(target_update)
        self.seed = int(seed)
        self.device = get_device(device)
        self.verbose = verbose
        self.logger = logger if logger is not None else _default_logger(log_dir, verbose)
        self.num_timesteps = 0
        #: (step, mean loss since the previous log) at every log
        self.loss_history: list[tuple[int, float]] = []

        encoder_kwargs = dict(encoder_kwargs or {})
        if "obs_mean" not in encoder_kwargs and "obs_std" not in encoder_kwargs:
            # TD3+BC's state normalisation (eps 1e-3), inside the encoder so the policy sees the same features
            encoder_kwargs["obs_mean"], encoder_kwargs["obs_std"] = dataset.observation_stats(1e-3)
        with th.random.fork_rng(devices=[]):
            # the initial weights depend on the seed only, without touching the caller's global RNG
            th.random.default_generator.manual_seed(self.seed)  # the CPU generator only: CUDA RNGs are left alone
            self.encoder = BisimEncoder(dataset.observation_space, **encoder_kwargs).to(self.device)
        self.target_encoder = self.encoder.make_target()
        # the target is frozen, so its weights are buffers: pair them with the online parameters by name
        target_buffers = dict(self.target_encoder.named_buffers())
        self._target_weights = [target_buffers[name] for name, _ in self.encoder.named_parameters()]
        self.encoder.train(True)
        self.optimizer = th.optim.Adam(self.encoder.parameters(), lr=self.learning_rate)

        # the whole dataset on the device once: a step then costs one index draw and one gather
        as_tensor = dict(device=self.device, dtype=th.float32)
        self.observations = th.as_tensor(dataset.observations, **as_tensor)
        self.next_observations = th.as_tensor(dataset.next_observations, **as_tensor)
        # the objective's normalised copy of the rewards (RS); dataset.rewards stays as it is for TD3BC
        self.scaled_rewards = self.objective.scale_rewards(th.as_tensor(dataset.rewards, device=self.device,
                                                                        dtype=th.float64)).float()
        self.terminals = th.as_tensor(dataset.terminals, device=self.device)
        self.generator = th.Generator(device=self.device)
        self.generator.manual_seed(self.seed)

    # ------------------------------------------------------------------ SB3 "model" protocol for callbacks
    def get_env(self) -> None:
        """Pretraining has no env (SB3's callbacks ask for one)."""
        return None

    # ------------------------------------------------------------------ one step
    def sample_indices(self, batch_size: int | None = None) -> th.Tensor:
        """Indices of a uniform batch of transitions, drawn with the pretrainer's seeded generator."""
        return th.randint(len(self.dataset), (batch_size or self.batch_size,), generator=self.generator,
                          device=self.device)

    def compute_loss(self, index: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """The objective's loss and (B, B) residual of the online encoder against the target on rows ``index``."""
        return self.objective.loss(self.encoder, self.target_encoder, self.observations[index],
                                   self.next_observations[index], self.scaled_rewards[index], self.terminals[index])

    def train_step(self) -> tuple[th.Tensor, th.Tensor]:
        """One gradient step on a fresh batch, then the EMA update of the target; returns the detached loss and residual."""
        loss, residual = self.compute_loss(self.sample_indices())
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        # phi-bar <- (1 - target_update) phi-bar + target_update phi (0.05 per step in the authors' code)
        polyak_update(self.encoder.parameters(), self._target_weights, self.target_update)
        return loss.detach(), residual.detach()

    # ------------------------------------------------------------------ checkpoints
    def _settings(self) -> dict[str, Any]:
        """What a checkpoint must agree on to be resumed by this pretrainer."""
        return dict(objective=self.objective.to_dict(), batch_size=self.batch_size, learning_rate=self.learning_rate,
                    target_update=self.target_update, seed=self.seed, n_transitions=len(self.dataset),
                    encoder_config={k: v for k, v in self.encoder.config.items() if k not in ("obs_mean", "obs_std")})

    def save_checkpoint(self, path: str | os.PathLike) -> None:
        """Write encoder, target, optimiser, step and RNG state to ``path`` (atomically; the old file is replaced)."""
        atomic_torch_save({
            "format": _CHECKPOINT_FORMAT,
            "settings": self._settings(),
            "num_timesteps": self.num_timesteps,
            "encoder": self.encoder.state_dict(),
            "target_encoder": self.target_encoder.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "loss_history": [list(item) for item in self.loss_history],
        }, os.fspath(path))

    def load_checkpoint(self, path: str | os.PathLike) -> None:
        """Resume from a :meth:`save_checkpoint` file; ``ValueError`` if it is corrupt or from other settings."""
        path = os.fspath(path)
        try:
            state = th.load(path, map_location=self.device, weights_only=True)
        except Exception as error:
            raise ValueError(f"{path}: not a readable pretraining checkpoint (corrupt or truncated?): "
                             f"{type(error).__name__}") from error
        if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: not a pretraining checkpoint (expected format '{_CHECKPOINT_FORMAT}')")
        if state["settings"] != self._settings():
            raise ValueError(f"{path}: the checkpoint was made with other settings; remove it or pass another "
                             f"checkpoint_path.\n  checkpoint: {state['settings']}\n  this run:   {self._settings()}")
        self.encoder.load_state_dict(state["encoder"])
        self.target_encoder.load_state_dict(state["target_encoder"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"].cpu())
        self.num_timesteps = int(state["num_timesteps"])
        self.loss_history = [(int(step), float(loss)) for step, loss in state["loss_history"]]

    # ------------------------------------------------------------------ the loop
    def learn(
        self,
        steps: int,
        callback: MaybeCallback = None,
        progress_bar: bool = False,
        log_interval: int = 1000,
        checkpoint_path: str | os.PathLike | None = None,
        checkpoint_freq: int = 10_000,
    ) -> BisimEncoder:
        """Train until ``num_timesteps == steps`` (resuming from ``checkpoint_path`` when it exists); return the encoder.

        The returned encoder is the online encoder itself (trainable), with ``metadata`` (the objective's settings,
        the steps) and ``target_state_dict`` (the EMA target) set, so that ``encoder.save(path)`` keeps both.
        """
        if checkpoint_path is not None and os.path.exists(checkpoint_path):
            self.load_checkpoint(checkpoint_path)
            if self.verbose >= 1:
                print(f"Resuming pretraining from {os.fspath(checkpoint_path)} at step {self.num_timesteps}")
        callbacks: list[BaseCallback] = []
        if isinstance(callback, BaseCallback):
            callbacks.append(callback)
        elif callback is not None:
            callbacks.extend(callback)  # type: ignore[arg-type]
        if progress_bar:
            callbacks.append(_PretrainProgressBar())
        callback_list = CallbackList(callbacks)
        callback_list.init_callback(self)  # type: ignore[arg-type]
        callback_list.on_training_start(dict(total_timesteps=steps, self=self), {})

        loss_sum = th.zeros((), device=self.device)
        residual_sum = th.zeros((), device=self.device)
        n_since_log = 0
        while self.num_timesteps < steps:
            loss, residual = self.train_step()
            self.num_timesteps += 1
            # running sums on the device: no host sync per step on CUDA
            loss_sum += loss
            residual_sum += residual.mean()
            n_since_log += 1
            if checkpoint_path is not None and self.num_timesteps % checkpoint_freq == 0:
                self.save_checkpoint(checkpoint_path)
            callback_list.update_locals(dict(loss=loss, residual=residual))
            continue_training = callback_list.on_step()
            if self.num_timesteps % log_interval == 0 or self.num_timesteps == steps or not continue_training:
                self._dump_logs(loss_sum, residual_sum, n_since_log)
                loss_sum.zero_()
                residual_sum.zero_()
                n_since_log = 0
            if not continue_training:
                break
        if checkpoint_path is not None:
            self.save_checkpoint(checkpoint_path)
        callback_list.on_training_end()
        self.encoder.metadata = {"objective": self.objective.name, **self.objective.to_dict(),
                                 "steps": self.num_timesteps, "batch_size": self.batch_size,
                                 "learning_rate": self.learning_rate, "target_update": self.target_update,
                                 "seed": self.seed, "dataset": self.dataset.source, "env_id": self.dataset.env_id}
        self.encoder.target_state_dict = {k: v.detach().clone() for k, v in self.target_encoder.state_dict().items()}
        return self.encoder

    def _dump_logs(self, loss_sum: th.Tensor, residual_sum: th.Tensor, n: int) -> None:
        if n == 0:
            return
        mean_loss = float(loss_sum) / n
        self.loss_history.append((self.num_timesteps, mean_loss))
        self.logger.record("bisim/loss", mean_loss)
        # the training batches' mean residual; BisimResidualCallback logs bisim/residual_* on a fixed batch
        self.logger.record("bisim/train_residual_mean", float(residual_sum) / n)
        self.logger.record("bisim/steps", self.num_timesteps)
        self.logger.dump(self.num_timesteps)


def pretrain_encoder(
    dataset: OfflineDataset | str | os.PathLike,
    objective: str = "simsr",
    expectile: float = 0.5,
    reward_scaling: str | None = "minmax",
    reward_scale: float | None = None,
    gamma: float = 0.99,
    steps: int = 100_000,
    batch_size: int = 256,
    learning_rate: float = 3e-4,
    target_update: float = 0.05,
    beta: float = 0.1,
    terminal_mask: bool = False,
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
) -> BisimEncoder:
    """Pretrain a :class:`BisimEncoder` on an offline dataset with a bisimulation objective (Algorithms 1-2).

    :param dataset: an ``OfflineDataset``, or anything ``load_dataset`` takes (a file, a generated dataset id)
    :param objective: ``"simsr"`` (SimSR_basic, cosine distance) or ``"mico"`` (MICo's U, per pair)
    :param expectile: tau of the expectile loss; 0.5 is the plain (halved) MSE, the paper's EBS uses 0.6 (SimSR)
        and 0.7 (MICo)
    :param reward_scaling: how the objective's copy of the rewards is normalised: ``"minmax"`` (the paper's RS),
        ``"standardize"`` (the appendix ablation) or None (raw rewards); ``dataset.rewards`` is never modified
    :param reward_scale: c_r; None gives ``1 - gamma`` when rewards are normalised (RS) and 1 otherwise
    :param gamma: c_k, the discount of the next-state distance
    :param steps: number of gradient steps (the paper uses 100k)
    :param batch_size: transitions per batch; the loss uses all ``batch_size^2`` pairs
    :param learning_rate: learning rate of Adam
    :param target_update: EMA rate of the target encoder per step (0.05 in the authors' code)
    :param beta: weight of MICo's angular term
    :param terminal_mask: drop the next-state term for pairs touching a terminal transition (off in the paper)
    :param encoder_kwargs: keyword arguments of ``BisimEncoder`` (``net_arch``, ``activation_fn``...); the
        observation statistics default to the dataset's mean and std (eps 1e-3)
    :param seed: seed of the initial weights and of the batch sampling (same seed, same losses)
    :param device: ``"cpu"``, ``"cuda"``... or ``"auto"`` (a GPU when there is one)
    :param callback: SB3 callback(s), called after every step with the pretrainer as their model
    :param progress_bar: show SB3's progress bar (tqdm and rich)
    :param logger: an SB3 ``Logger``; by default a silent one, printing when ``verbose`` and writing csv and
        tensorboard to ``log_dir`` when given
    :param log_dir: folder of the default logger's csv and tensorboard files
    :param log_interval: record and dump ``bisim/loss`` and ``bisim/train_residual_mean`` every this many steps
    :param checkpoint_path: checkpoint file; written every ``checkpoint_freq`` steps and at the end, and resumed
        from when it exists at the start (its settings must match)
    :param checkpoint_freq: steps between checkpoints
    :param verbose: 0 silent, 1 log to stdout
    :return: the trained online encoder, trainable, with ``metadata`` and the target weights (``encoder.save`` keeps
        both; ``BisimEncoder(space, pretrained=path)`` loads it frozen)
    """
    trainer = BisimPretrainer(dataset, objective=objective, expectile=expectile, reward_scaling=reward_scaling,
                              reward_scale=reward_scale, gamma=gamma, batch_size=batch_size, learning_rate=learning_rate,
                              target_update=target_update, beta=beta, terminal_mask=terminal_mask,
                              encoder_kwargs=encoder_kwargs, seed=seed, device=device, logger=logger, log_dir=log_dir,
                              verbose=verbose)
    return trainer.learn(steps, callback=callback, progress_bar=progress_bar, log_interval=log_interval,
                         checkpoint_path=checkpoint_path, checkpoint_freq=checkpoint_freq)
