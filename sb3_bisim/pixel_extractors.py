"""The image encoder: DrQ-v2's convolutional encoder with a Linear-LayerNorm-Tanh head, and random-shift augmentation.

:class:`PixelBisimEncoder` is the pixel counterpart of :class:`~sb3_bisim.extractors.BisimEncoder` and shares its
behaviour: ``save`` writes one torch file (config, weights, EMA target, metadata), ``pretrained=path`` rebuilds it
frozen (weights as buffers, eval mode whatever ``train()`` says), and TD3BC/DrQBC keep it frozen in all four
extractors (actor, critic and their targets) and again after ``load``.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn
from torch.nn import functional as F

from sb3_bisim.errors import ModelFileError
from sb3_bisim.extractors import BaseEncoder, BisimEncoder

#: the value of ``format`` in a file written by ``PixelBisimEncoder.save``
_PIXEL_ENCODER_FORMAT = "sb3_bisim.PixelBisimEncoder"
_PIXEL_ENCODER_FORMAT_VERSION = 1

__all__ = ["PixelBisimEncoder", "conv_output_shape", "make_encoder", "random_shift"]


def random_shift(images: th.Tensor, pad: int = 4, generator: th.Generator | None = None) -> th.Tensor:
    """DrQ's random shift: pad each image by ``pad`` pixels (replicating the border), then crop a random window of the
    original size, the shift drawn per image. ``pad = 0`` returns ``images`` unchanged.

    An integer-shift crop, equivalent to DrQ-v2's bilinear ``grid_sample`` at integer shifts.

    :param images: ``(B, C, H, W)`` (any dtype; uint8 stays uint8)
    :param pad: the largest shift in pixels
    :param generator: draws the shifts (on the images' device); default torch's global generator
    :return: the shifted images, same shape and dtype
    """
    if pad <= 0:
        return images
    n, _, height, width = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate").to(images.dtype)
    shifts = th.randint(0, 2 * pad + 1, (2, n), device=images.device, generator=generator)
    rows = (shifts[0][:, None] + th.arange(height, device=images.device)[None, :])[:, :, None]  # (B, H, 1)
    cols = (shifts[1][:, None] + th.arange(width, device=images.device)[None, :])[:, None, :]  # (B, 1, W)
    batch = th.arange(n, device=images.device)[:, None, None]
    return padded.permute(0, 2, 3, 1)[batch, rows, cols].permute(0, 3, 1, 2).contiguous()


def conv_output_shape(image_shape: Sequence[int], n_layers: int = 4, n_filters: int = 32) -> tuple[int, int, int]:
    """Output shape of the conv stack: 3x3 kernels, no padding, stride 2 then 1 (32 x 35 x 35 at 84 px)."""
    _, height, width = image_shape
    for i in range(n_layers):
        stride = 2 if i == 0 else 1
        height, width = (height - 3) // stride + 1, (width - 3) // stride + 1
    if height < 1 or width < 1:
        raise ValueError(f"PixelBisimEncoder: images of shape {tuple(image_shape)} are too small for {n_layers} 3x3 "
                         "convolutions")
    return n_filters, height, width


def _orthogonal_init(module: nn.Module) -> None:
    # DrQ-v2's initialisation: orthogonal weights (ReLU gain for convolutions), zero biases
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        nn.init.orthogonal_(module.weight, nn.init.calculate_gain("relu"))
        nn.init.zeros_(module.bias)


class PixelBisimEncoder(BaseEncoder):
    """DrQ-v2's image encoder (V-D4RL's DrQ+BC) with a features head, as an SB3 features extractor.

    Layers: ``obs / 255 - 0.5``; ``n_layers`` convolutions 3x3 with ``n_filters`` channels, strides 2, 1, 1, 1, no
    padding, ReLU after each (DrQ-v2's ``Encoder``); flatten; ``Linear(repr_dim, features_dim)``, ``LayerNorm``,
    ``Tanh`` (DrQ-v2's trunk; 256 features for a pretrained bisimulation encoder, 50 in DrQ+BC). Orthogonal
    initialisation as DrQ-v2. The input is a uint8 (or float 0-255) frame stack ``(B, 3k, H, W)``: the scaling is
    inside, so SB3 must not divide by 255 again (``normalize_images=False`` in the policy kwargs; DrQBC sets it).

    ``detach_convnet=True`` stops the gradient after the convolutions (DrQ+BC's actor, whose loss never trains the
    convolutions). Everything else (``pretrained=``, ``frozen``, :meth:`freeze`, :meth:`save`, :meth:`load`,
    :meth:`make_target`) behaves as in :class:`BisimEncoder`.

    :param observation_space: ``Box(0, 255, (3k, H, W), uint8)``
    :param features_dim: output features
    :param n_filters: channels of every convolution
    :param n_layers: number of convolutions
    :param pretrained: a file written by :meth:`save`; the encoder is rebuilt from it
    :param frozen: with ``pretrained``, freeze the weights
    :param detach_convnet: no gradient through the convolutions
    """

    file_format: ClassVar[str] = _PIXEL_ENCODER_FORMAT
    file_version: ClassVar[int] = _PIXEL_ENCODER_FORMAT_VERSION
    supports_feature_normalization: ClassVar[bool] = False
    feature_normalization_refusal: ClassVar[str] = "the trunk's LayerNorm normalises the image features"

    def __init__(self, observation_space: spaces.Box, features_dim: int = 256, n_filters: int = 32, n_layers: int = 4,
                 pretrained: str | os.PathLike | None = None, frozen: bool = True, detach_convnet: bool = False):
        payload = None
        if pretrained is not None:
            payload = self.read_file(pretrained)
            config = payload["config"]
            try:
                saved_shape = tuple(int(d) for d in config["observation_shape"])
                features_dim, n_filters, n_layers = (int(config[k]) for k in ("features_dim", "n_filters", "n_layers"))
            except (KeyError, TypeError, ValueError) as error:
                raise ModelFileError(f"{os.fspath(pretrained)}: key 'config': malformed encoder config ({error!r})") from error
            if saved_shape != tuple(observation_space.shape):
                raise ModelFileError(f"{os.fspath(pretrained)}: the encoder was trained on observations of shape "
                                     f"{saved_shape}, the observation space has shape {tuple(observation_space.shape)}")
        if len(observation_space.shape) != 3:
            raise ValueError(f"PixelBisimEncoder: expected an image observation space (C, H, W), got shape "
                             f"{observation_space.shape}")
        super().__init__(observation_space, int(features_dim), pretrained)
        channels = int(observation_space.shape[0])
        layers: list[nn.Module] = []
        for i in range(int(n_layers)):
            layers += [nn.Conv2d(channels if i == 0 else n_filters, n_filters, 3, stride=2 if i == 0 else 1), nn.ReLU()]
        self.convnet = nn.Sequential(*layers, nn.Flatten())
        self.repr_dim = int(np.prod(conv_output_shape(observation_space.shape, n_layers, n_filters)))
        self.head = nn.Sequential(nn.Linear(self.repr_dim, features_dim), nn.LayerNorm(features_dim), nn.Tanh())
        self.apply(_orthogonal_init)
        self.detach_convnet = bool(detach_convnet)
        self.config = dict(observation_shape=[int(d) for d in observation_space.shape], features_dim=int(features_dim),
                           n_filters=int(n_filters), n_layers=int(n_layers))
        if payload is not None:
            self._load_payload(payload, frozen)

    def architecture_kwargs(self) -> dict[str, Any]:
        """Constructor arguments that rebuild this encoder's layers (not its weights)."""
        return dict(features_dim=self.config["features_dim"], n_filters=self.config["n_filters"],
                    n_layers=self.config["n_layers"], detach_convnet=self.detach_convnet)

    @staticmethod
    def space_of(shape: Sequence[int]) -> spaces.Box:
        """The observation space a file's ``observation_shape`` stands for: uint8 frame stacks."""
        return spaces.Box(0, 255, shape=tuple(int(d) for d in shape), dtype=np.uint8)

    def conv_features(self, observations: th.Tensor) -> th.Tensor:
        """The flattened convolution output ``(B, repr_dim)`` of uint8 (or 0-255 float) frame stacks."""
        return self.convnet(observations.float() / 255.0 - 0.5)

    def raw_features(self, observations: th.Tensor) -> th.Tensor:
        # forward is the base's: these features (feature_normalizer is always None here)
        hidden = self.conv_features(observations)
        return self.head(hidden.detach() if self.detach_convnet else hidden)



def make_encoder(observation_space: spaces.Space, **kwargs: Any) -> BaseEncoder:
    """The package's encoder for an observation space: a :class:`PixelBisimEncoder` for image frame stacks
    (``Box(0, 255, (C, H, W), uint8)``), a :class:`~sb3_bisim.extractors.BisimEncoder` for a vector ``Box``.

    :param observation_space: the observation space
    :param kwargs: the encoder's keyword arguments (``features_dim``, ``pretrained``, ``net_arch``...)
    :return: the encoder
    :raises ValueError: for a space neither encoder takes, or a setting the chosen one does not have (e.g.
        feature normalisation of an image encoder)
    """
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(f"make_encoder: expected a Box observation space (states or image frame stacks), got "
                         f"{type(observation_space).__name__}")
    is_image = len(observation_space.shape) == 3 and observation_space.dtype == np.uint8
    cls: type[BaseEncoder] = PixelBisimEncoder if is_image else BisimEncoder
    if not cls.supports_feature_normalization and any(kwargs.get(k) is not None for k in ("feature_mean", "feature_std")):
        raise ValueError(f"make_encoder: feature_mean/feature_std: {cls.__name__} has no feature normalisation "
                         f"({cls.feature_normalization_refusal})")
    accepted = set(inspect.signature(cls.__init__).parameters) - {"self", "observation_space"}
    unknown = sorted(set(kwargs) - accepted)
    if unknown:
        raise ValueError(f"make_encoder: {cls.__name__} for observations of shape {observation_space.shape} takes no "
                         f"{', '.join(unknown)}; its settings are {', '.join(sorted(accepted))}")
    return cls(observation_space, **{k: v for k, v in kwargs.items() if k not in ("feature_mean", "feature_std")
                                     or cls.supports_feature_normalization})
