"""TD3BC's train step keeps its logged values on the device: no host sync per step, the same logged means."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_bisim import TD3BC, OfflineDataset

TRAIN_KEYS = ("train/actor_loss", "train/critic_loss", "train/bc_loss", "train/q_mean", "train/lambda")


def small_dataset(n: int = 400, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 4)).astype(np.float32)
    return OfflineDataset(observations=obs[:-1], actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                          rewards=rng.normal(size=n).astype(np.float32), next_observations=obs[1:],
                          terminals=rng.random(n) < 0.02, timeouts=np.zeros(n, bool))


class Capture(KVWriter):
    """Keeps every dump: ``(step, {key: value})``."""

    def __init__(self):
        self.dumps: list[tuple[int, dict]] = []

    def write(self, key_values, key_excluded, step=0):
        self.dumps.append((step, dict(key_values)))


class ItemEveryStep:
    """Today's logging, as the reference: ``.item()`` of each value at its step, into ``record_mean``."""

    def __init__(self, model: TD3BC):
        self.model = model

    def __bool__(self) -> bool:
        return False

    def add(self, group: str, value: th.Tensor) -> None:
        values = [value.item()] if value.dim() == 0 else value.tolist()
        for key, v in zip(TD3BC.train_log_keys[group], values):
            self.model._logger.record_mean(key, v)


class DumpAt(BaseCallback):
    """Dumps the logger at some steps, as an evaluation callback does (between the model's own dumps)."""

    def __init__(self, steps):
        super().__init__()
        self.steps = set(steps)

    def _on_step(self) -> bool:
        if self.num_timesteps in self.steps:
            self.logger.record("eval/marker", self.num_timesteps)
            self.logger.dump(self.num_timesteps)
        return True


def run(reference: bool, steps: int = 230, log_interval: int = 50, **kwargs) -> list[tuple[int, dict]]:
    model = TD3BC("MlpPolicy", None, dataset=small_dataset(), seed=3, batch_size=32,
                  policy_kwargs=dict(net_arch=[32, 32]), **kwargs)
    capture = Capture()
    model.set_logger(Logger(None, [capture]))
    if reference:
        model._train_logs = ItemEveryStep(model)
    model.learn(steps, log_interval=log_interval, callback=DumpAt([37, 101, 102]))
    model.logger.dump(steps)  # what is left after the last dump
    return capture.dumps


@pytest.mark.parametrize("device_sampling", [False, True])
def test_logged_means_equal_those_of_item_at_every_step(device_sampling: bool):
    kwargs = dict(replay_buffer_kwargs=dict(device_sampling=device_sampling))
    ours, reference = run(False, **kwargs), run(True, **kwargs)
    assert [step for step, _ in ours] == [step for step, _ in reference]
    assert len(ours) == 4 + 3 + 1  # dumps at 50, 100, 150, 200, the callback's 37, 101, 102, and the last
    for (step, got), (_, expected) in zip(ours, reference):
        train = {k: v for k, v in expected.items() if k.startswith("train/")}
        assert {k: v for k, v in got.items() if k.startswith("train/")} == train, step  # exactly equal
    keys = set().union(*(d.keys() for _, d in ours))
    assert set(TRAIN_KEYS) <= keys
    first = dict(ours)[37]
    assert first["train/critic_loss"] == pytest.approx(first["train/critic_loss"])  # a float, not a tensor
    assert isinstance(first["train/actor_loss"], float)


def test_no_host_sync_in_the_training_step(monkeypatch: pytest.MonkeyPatch):
    model = TD3BC("MlpPolicy", None, dataset=small_dataset(), seed=0, batch_size=32, policy_kwargs=dict(net_arch=[32]))
    model.set_logger(Logger(None, [Capture()]))
    model.learn(4)  # set-up outside the count
    calls = {"item": 0, "tolist": 0}
    original_item, original_tolist = th.Tensor.item, th.Tensor.tolist

    def item(self):
        calls["item"] += 1
        return original_item(self)

    def tolist(self):
        calls["tolist"] += 1
        return original_tolist(self)

    monkeypatch.setattr(th.Tensor, "item", item)
    monkeypatch.setattr(th.Tensor, "tolist", tolist)
    model.learn(400, log_interval=100, reset_num_timesteps=False)
    assert calls["item"] == 0
    assert calls["tolist"] <= 2 * 4  # one per group at each of the 4 dumps, not one per step
    assert calls["tolist"] >= 2
    assert len(model._train_logs._recent["critic"]) < 100  # what is left since the last dump


def test_pending_values_are_stacked_in_chunks():
    model = TD3BC("MlpPolicy", None, dataset=small_dataset(), seed=0, batch_size=16, policy_kwargs=dict(net_arch=[8]))
    capture = Capture()
    model.set_logger(Logger(None, [capture]))
    model._train_logs.chunk = 16
    model.learn(100, log_interval=1000)
    pending = model._train_logs
    assert pending._chunks["critic"] and all(len(c) == 16 for c in pending._chunks["critic"])
    assert len(pending._recent["critic"]) < 16
    model.logger.dump(100)
    assert capture.dumps[-1][1]["train/n_updates"] == 100
    assert not pending
