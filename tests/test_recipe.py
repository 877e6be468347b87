"""The collection recipes: ``sampled`` (D4RL's: actions drawn from the behaviour policy's distribution, log-probs
stored) beside ``mean`` (the policy's mean action, the package's first recipe, kept byte for byte)."""

from __future__ import annotations

import json
import platform

import gymnasium as gym
import h5py
import mujoco
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution

from sb3_bisim.data import load_dataset
from sb3_bisim.data.actor_file import SAMPLING_ACTOR_FORMAT, PolicyFileError, load_policy
from sb3_bisim.data.generate import BehaviourSampler, arrays_hash, make_dataset
from sb3_bisim.data.paths import METADATA_KEY, PACKAGE_POLICY_DIR
from sb3_bisim.data.registry import DATASETS, RECIPES, TD3_SAMPLING_STD, stale_reason

#: arrays_hash of ``make_dataset(id, size=500, seed=0)`` on the bundled policies, recorded with the code before the
#: recipes existed, by (mujoco release, machine): the ``mean`` recipe must keep giving these bytes
GOLDEN_MEAN = {("4.2.0", "x86_64"): {
    "hopper-medium-v5": ("b2411499885334747d4c2cda844c2e2423734b8eb26766431fbc2d0936fc4c90",
                         "4e42b239b443df2d3abf428b2db557fc8dde4896defb3133c04c6061d7523c99"),
    "halfcheetah-medium-expert-v5": ("af3434edb39e7e567d37f512d80ca6a1c491183b65203cba7e6b31c295dd06eb",
                                     "7a2552ac6aedc02cc064f697521d9e215bd9822b1ad7d40a0219b82b6fd58407"),
}}
ARRAYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


@pytest.fixture(scope="module")
def hopper_policy():
    return load_policy(PACKAGE_POLICY_DIR / "hopper-medium-sampled.pt")


@pytest.fixture(scope="module")
def states():
    """Four hopper states of a short rollout of the medium policy's mean action (states its data visits)."""
    env, policy, out = gym.make("Hopper-v5"), load_policy(PACKAGE_POLICY_DIR / "hopper-medium-sampled.pt"), []
    obs, _ = env.reset(seed=0)
    for step in range(40):
        obs = env.step(policy(obs[None].astype(np.float32))[0])[0]
        if step % 10 == 9:
            out.append(obs.astype(np.float32))
    env.close()
    return np.stack(out)


def test_the_sampled_actor_files_hold_the_log_std_head(hopper_policy):
    assert hopper_policy.meta["format"] == SAMPLING_ACTOR_FORMAT and hopper_policy.log_std is not None
    for env in ("hopper", "walker2d"):
        for level in ("medium", "expert"):
            assert load_policy(PACKAGE_POLICY_DIR / f"{env}-{level}-sampled.pt").log_std is not None


def test_sampled_actions_spread_around_the_mean_by_the_policys_std(hopper_policy, states):
    mean, std = hopper_policy.distribution(states)
    repeated = np.repeat(states, 20_000, axis=0)
    actions, _ = hopper_policy.sample(repeated, np.random.default_rng(1))
    pre_tanh = np.arctanh(np.clip(actions, -1 + 1e-6, 1 - 1e-6)).reshape(len(states), 20_000, -1).astype(np.float64)
    np.testing.assert_allclose(pre_tanh.mean(axis=1), mean, atol=0.05)
    np.testing.assert_allclose(pre_tanh.std(axis=1), std, rtol=0.05, atol=0.01)
    assert (std > 1e-3).all()  # a real spread: not the mean action
    assert not np.allclose(actions[:100], hopper_policy(repeated[:100]), atol=1e-3)


def test_the_log_probs_are_sb3s_squashed_gaussian(hopper_policy, states):
    _, log_probs = hopper_policy.sample(states, np.random.default_rng(2))
    mean, std = hopper_policy.distribution(states)
    # the same draws, through SB3's own distribution: log p of tanh(u) given the pre-tanh sample u
    u = th.as_tensor(mean + std * np.random.default_rng(2).standard_normal(mean.shape), dtype=th.float64)
    distribution = SquashedDiagGaussianDistribution(mean.shape[1]).proba_distribution(
        th.as_tensor(mean, dtype=th.float64), th.as_tensor(np.log(std), dtype=th.float64))
    expected = distribution.log_prob(th.tanh(u), u).numpy()
    np.testing.assert_allclose(log_probs, expected, rtol=1e-4, atol=1e-4)


def test_a_td3_actor_is_sampled_with_clipped_gaussian_noise(states):
    policy = load_policy(PACKAGE_POLICY_DIR / "halfcheetah-medium.pt")
    obs = np.repeat(np.random.default_rng(0).normal(size=(1, 17)).astype(np.float32), 20_000, axis=0)
    actions, log_probs = BehaviourSampler(policy, np.random.default_rng(3))(obs)
    inside = np.abs(actions) < 1 - 1e-6
    spread = (actions - policy(obs))[inside]
    assert abs(spread.std() - TD3_SAMPLING_STD) < 0.01 and (np.abs(actions) <= 1).all()
    assert np.isfinite(log_probs).all() and log_probs.shape == (len(obs),)


def test_a_sac_actor_without_its_log_std_head_cannot_be_sampled():
    with pytest.raises(PolicyFileError, match="log-std head"):
        BehaviourSampler(load_policy(PACKAGE_POLICY_DIR / "hopper-medium.pt"), np.random.default_rng(0))


def test_a_sampled_dataset_stores_log_probs_and_names_its_recipe(tmp_path):
    path = make_dataset("hopper-medium-sampled-v5", size=600, out=tmp_path / "s.hdf5", progress_bar=False,
                        policies=PACKAGE_POLICY_DIR)
    dataset = load_dataset(path)
    assert dataset.metadata["recipe"] == "sampled" and dataset.metadata["recipe_description"] == RECIPES["sampled"]
    log_probs = dataset.infos["action_log_probs"]
    assert log_probs.shape == (len(dataset),) and np.isfinite(log_probs).all()
    policy = load_policy(PACKAGE_POLICY_DIR / "hopper-medium-sampled.pt")
    assert not np.allclose(dataset.actions, policy(dataset.observations), atol=1e-3)  # not the mean action
    assert DATASETS["hopper-medium-sampled-v5"].recipe == "sampled" and DATASETS["hopper-medium-v5"].recipe == "mean"


def test_a_mean_recipe_file_under_a_sampled_id_is_stale(tmp_path):
    path = make_dataset("hopper-medium-v5", size=300, out=tmp_path / "m.hdf5", progress_bar=False,
                        policies=PACKAGE_POLICY_DIR)
    assert stale_reason("hopper-medium-v5", path, PACKAGE_POLICY_DIR) is None
    reason = stale_reason("hopper-medium-sampled-v5", path, PACKAGE_POLICY_DIR)
    assert reason is not None and "'mean' recipe" in reason
    with h5py.File(path, "r") as file:
        assert "recipe" not in json.loads(file[METADATA_KEY][()])["metadata"]  # the old files' metadata, unchanged


@pytest.mark.parametrize("dataset_id", list(GOLDEN_MEAN[("4.2.0", "x86_64")]))
def test_the_mean_recipe_gives_the_bytes_it_gave_before(tmp_path, dataset_id):
    golden = GOLDEN_MEAN.get((mujoco.__version__, platform.machine()), {}).get(dataset_id)
    if golden is None:
        pytest.skip(f"no recorded hash for mujoco {mujoco.__version__} on {platform.machine()}")
    dataset = load_dataset(make_dataset(dataset_id, size=500, seed=0, out=tmp_path / "d.hdf5", progress_bar=False,
                                        policies=PACKAGE_POLICY_DIR))
    assert arrays_hash({"actions": dataset.actions}) == golden[0]
    assert arrays_hash({k: getattr(dataset, k) for k in ARRAYS}) == golden[1]
    assert "action_log_probs" not in dataset.infos
