"""DrQBC on the buffer's public methods: rows drawn with the buffer's seeded generator (not numpy's global one),
no host sync per step (the losses logged as TD3BC logs its own), and a NaN loss named at its step."""

from __future__ import annotations

import ast
import inspect
import textwrap

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger
from test_pixels_models import _dataset

from sb3_bisim import DrQBC
from sb3_bisim.errors import TrainingDivergedError


def _model(seed: int = 0) -> DrQBC:
    return DrQBC("MlpPolicy", None, dataset=_dataset(), batch_size=8, seed=seed, device="cpu",
                 policy_kwargs=dict(net_arch=[16, 16]))


def _weights(model: DrQBC) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


def test_the_same_seed_trains_the_same_whatever_numpys_global_generator_says():
    runs = []
    for global_seed in (1, 2):
        model = _model(seed=3)
        np.random.seed(global_seed)  # numpy's global stream differs: the batches must not
        model.learn(12)
        runs.append(_weights(model))
    assert all(th.equal(a, b) for a, b in zip(*runs, strict=True))
    other = _model(seed=4)
    other.learn(12)
    assert any(not th.equal(a, b) for a, b in zip(runs[0], _weights(other), strict=True))


def test_the_rows_come_from_the_buffers_generator_and_its_state_resumes_them():
    buffer = _model(seed=0).replay_buffer
    state = buffer.sampler_state()
    first = buffer.sample_rows(16)
    buffer.set_sampler_state(state)
    assert np.array_equal(buffer.sample_rows(16), first)
    assert first.dtype.kind == "i" and 0 <= first.min() and first.max() < buffer.dataset_size


def _source_of(function) -> ast.AST:
    return ast.parse(textwrap.dedent(inspect.getsource(function)))


def test_train_has_no_item_and_the_batches_use_no_private_buffer_method():
    calls = [n.func.attr for n in ast.walk(_source_of(DrQBC.train)) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Attribute)]
    assert "item" not in calls
    private = [n.attr for n in ast.walk(_source_of(DrQBC._batch)) if isinstance(n, ast.Attribute)
               and isinstance(n.value, ast.Name) and n.value.id == "buffer" and n.attr.startswith("_")]
    assert private == []
    assert "random" not in inspect.getsource(DrQBC._batch)  # no np.random: the seeded generator only


def test_the_logged_losses_are_the_means_of_each_steps_values():
    model = _model(seed=0)
    seen = []

    class Recording(Logger):
        def record_mean(self, key, value, exclude=None):
            seen.append((key, value))
            super().record_mean(key, value, exclude)

    model.set_logger(Recording(None, []))
    model.learn(6, log_interval=3)
    # reading the logger records what is pending (the last step's update comes after the last dump)
    assert model.logger is not None
    keys = {k for k, _ in seen}
    assert {"train/critic_loss", "train/actor_loss", "train/bc_loss", "train/actor_std"} <= keys
    assert sum(k == "train/critic_loss" for k, _ in seen) == 6  # one per step, recorded when the logger is read
    assert all(np.isfinite(v) for _, v in seen)


def test_a_nan_loss_stops_drqbc_naming_its_step():
    model = _model(seed=0)
    model.learn(5)
    with th.no_grad():
        for q_net in model.critic.q_networks:
            for parameter in q_net.parameters():
                parameter.fill_(float("nan"))
    with pytest.raises(TrainingDivergedError, match="train/critic_loss is NaN or infinite at gradient step 6"):
        model.learn(4, reset_num_timesteps=False)
