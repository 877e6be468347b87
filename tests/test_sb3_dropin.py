"""The encoder as a drop-in features extractor of SB3's own algorithms (SAC, TD3, DDPG, PPO, A2C and sb3-contrib's
TQC): frozen (its tensors are the file's, before and after learning) or fine-tuned (its weights change, its
normalisation statistics stay the dataset's), with or without a shared extractor, through SB3's save and load."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import TQC
from stable_baselines3 import A2C, DDPG, PPO, SAC, TD3

from sb3_bisim import BisimEncoder, PixelBisimEncoder, make_pixel_env

OFF_POLICY = (SAC, TD3, DDPG, TQC)
ALGOS = (*OFF_POLICY, PPO, A2C)
SPACE = spaces.Box(-np.inf, np.inf, (3,), np.float32)  # Pendulum-v1


@pytest.fixture(scope="module")
def encoder_file(tmp_path_factory):
    """An encoder file with observation statistics and feature normalisation, as a pretraining would leave it."""
    encoder = BisimEncoder(SPACE, features_dim=16, net_arch=[16, 16], obs_mean=[0.1, -0.2, 0.3], obs_std=[1.5, 2.0, 4.0])
    encoder.set_feature_normalization(np.full(16, 0.05), np.full(16, 0.5))
    path = tmp_path_factory.mktemp("encoder") / "encoder.pt"
    encoder.save(path)
    return path


def _model(algo, encoder_file, frozen: bool, share: bool):
    policy_kwargs = dict(features_extractor_class=BisimEncoder, net_arch=[16, 16], share_features_extractor=share,
                         features_extractor_kwargs=dict(pretrained=str(encoder_file), frozen=frozen))
    extra = dict(learning_starts=50, buffer_size=1000) if algo in OFF_POLICY else dict(n_steps=64)
    return algo("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, seed=0, device="cpu", **extra)


def _extractors(model) -> list[BisimEncoder]:
    policy = model.policy
    names = ("features_extractor", "pi_features_extractor", "vf_features_extractor")
    found = [getattr(policy, n) for n in names if isinstance(getattr(policy, n, None), BisimEncoder)]
    for net in ("actor", "critic", "actor_target", "critic_target"):
        found += [getattr(policy, net).features_extractor] if hasattr(policy, net) else []
    return list({id(e): e for e in found}.values())


def _same(a: dict, b: dict, keys) -> bool:
    return all(th.equal(a[k], b[k]) for k in keys)


@pytest.mark.parametrize("share", [False, True], ids=["separate", "shared"])
@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_frozen_encoder_keeps_the_files_tensors_through_learning_and_saves_and_loads(algo, share, encoder_file,
                                                                                       tmp_path):
    model = _model(algo, encoder_file, frozen=True, share=share)
    reference = BisimEncoder.load(encoder_file).state_dict()
    extractors = _extractors(model)
    assert extractors and all(e.frozen and not list(e.parameters()) for e in extractors)
    # PPO and A2C re-draw the extractor's layers (ortho_init): a pretrained encoder keeps the file's weights
    assert all(_same(e.state_dict(), reference, reference) for e in extractors)
    model.learn(200)
    assert all(_same(e.state_dict(), reference, reference) for e in extractors)
    obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    actions = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model.zip")
    loaded = algo.load(tmp_path / "model.zip", device="cpu")
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)
    assert all(_same(e.state_dict(), reference, reference) for e in _extractors(loaded))


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_a_fine_tuned_encoder_learns_and_keeps_the_datasets_statistics(algo, encoder_file):
    model = _model(algo, encoder_file, frozen=False, share=False)
    reference = BisimEncoder.load(encoder_file).state_dict()
    statistics = [k for k in reference if "normalizer" in k]
    weights = [k for k in reference if k.startswith("mlp.")]
    extractors = _extractors(model)
    assert all(not e.frozen and list(e.parameters()) for e in extractors)
    assert all(_same(e.state_dict(), reference, reference) for e in extractors)  # it starts from the file
    model.learn(300)
    trained = [e for e in extractors if not _same(e.state_dict(), reference, weights)]
    assert trained, "no extractor's weights changed"
    assert all(_same(e.state_dict(), reference, statistics) for e in extractors)  # buffers: never trained


def test_the_pixel_encoder_in_sac_on_a_pixel_env(tmp_path):
    env = make_pixel_env("Hopper-v5", 32, frame_stack=3)
    encoder = PixelBisimEncoder(env.observation_space, features_dim=16, n_filters=8, n_layers=2)
    encoder.save(tmp_path / "pixel.pt")
    reference = PixelBisimEncoder.load(tmp_path / "pixel.pt").state_dict()
    model = SAC("CnnPolicy", env, buffer_size=200, learning_starts=10, batch_size=8, seed=0, device="cpu",
                policy_kwargs=dict(features_extractor_class=PixelBisimEncoder, normalize_images=False, net_arch=[16],
                                   features_extractor_kwargs=dict(pretrained=str(tmp_path / "pixel.pt"))))
    model.learn(30)
    for extractor in (model.actor.features_extractor, model.critic.features_extractor):
        assert isinstance(extractor, PixelBisimEncoder) and extractor.frozen
        assert _same(extractor.state_dict(), reference, reference)
    obs = env.observation_space.sample()
    action = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "sac.zip")
    np.testing.assert_array_equal(SAC.load(tmp_path / "sac.zip", device="cpu").predict(obs, deterministic=True)[0],
                                  action)
    env.close()
