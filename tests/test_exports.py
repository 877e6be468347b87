"""What an SB3 user imports from ``sb3_bisim`` directly: the state and the pixel halves alike."""

from __future__ import annotations

import sb3_bisim


def test_every_name_in_all_is_importable_from_the_package():
    assert all(hasattr(sb3_bisim, name) for name in sb3_bisim.__all__)


def test_the_pixel_classes_are_exported_beside_the_state_ones():
    from sb3_bisim import TD3BC, DrQBC, ImageDataset, PixelBisimEncoder, PixelReplayBuffer, make_pixel_env
    from sb3_bisim.data.image_dataset import ImageDataset as Dataset
    from sb3_bisim.drqbc import DrQBC as Algorithm

    assert issubclass(DrQBC, TD3BC) and DrQBC is Algorithm and ImageDataset is Dataset
    assert {"DrQBC", "ImageDataset", "PixelBisimEncoder", "PixelReplayBuffer", "make_pixel_env"} <= set(sb3_bisim.__all__)
    assert callable(make_pixel_env) and PixelBisimEncoder.__name__ == "PixelBisimEncoder" and PixelReplayBuffer
