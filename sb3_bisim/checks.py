"""Checks of numeric settings and of tensors read from files: finite, of the right kind, in range.

A NaN compares False with everything, so a check written ``if value < 0: raise`` lets it through; these checks are
written the other way round (``if not low <= value: raise``) and test finiteness first.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th

__all__ = ["MAX_JSON_DEPTH", "check_finite_tensors", "check_number", "parse_json", "printable"]

#: the deepest nesting of lists and objects accepted in a JSON record read from a file (ours nest a few levels)
MAX_JSON_DEPTH = 32


def check_number(name: str, value: Any, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False, integer: bool = False) -> Any:
    """Return ``value`` when it is a finite number in range, else raise ``ValueError`` naming ``name``.

    :param name: the setting, as the message names it (``"TD3BC: alpha"``)
    :param value: the value to check (a bool is not a number here)
    :param low: the smallest value allowed (None: no bound)
    :param high: the largest value allowed (None: no bound)
    :param low_open: ``low`` itself is not allowed
    :param high_open: ``high`` itself is not allowed
    :param integer: the value must be an integer
    :return: ``value`` unchanged
    """
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise ValueError(f"{name}: expected {'an integer' if integer else 'a number'}, got "
                         f"{type(value).__name__} {value!r:.40}")
    if not math.isfinite(float(value)):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    too_low = low is not None and (value <= low if low_open else value < low)
    too_high = high is not None and (value >= high if high_open else value > high)
    if too_low or too_high:
        left = "-inf" if low is None else f"{low:g}"
        right = "inf" if high is None else f"{high:g}"
        interval = f"{'(' if low_open or low is None else '['}{left}, {right}{')' if high_open or high is None else ']'}"
        raise ValueError(f"{name}: expected a value in {interval}, got {value!r}")
    return value


def check_finite_tensors(tensors: Mapping[str, Any], where: str) -> None:
    """Raise ``ValueError`` naming the first entry of ``tensors`` that is not a tensor or holds NaN or infinity.

    :param tensors: a state dict (name -> tensor)
    :param where: what holds them, for the message (``"file.pt: key 'state_dict'"``)
    """
    for key, tensor in tensors.items():
        if not isinstance(tensor, th.Tensor):
            raise ValueError(f"{where}, entry {str(key)[:80]!r}: expected a tensor, got {type(tensor).__name__}")
        if (tensor.is_floating_point() or tensor.is_complex()) and not bool(th.isfinite(tensor).all()):
            raise ValueError(f"{where}, entry {str(key)[:80]!r}: expected finite values, got NaN or infinity")


def parse_json(text: str | bytes, where: str) -> Any:
    """Parse JSON read from a file; ``ValueError`` naming ``where`` when it is not UTF-8 JSON or nests too deep.

    :param text: the file's text (or bytes, decoded as UTF-8)
    :param where: the file and key, for the message (``"run.json"``, ``"file.hdf5: key 'metadata/sb3_bisim'"``)
    :return: the parsed value, nested at most :data:`MAX_JSON_DEPTH` levels
    """
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        value = json.loads(text)
    except UnicodeDecodeError as error:
        raise ValueError(f"{where}: expected JSON in UTF-8, got undecodable bytes ({error.reason})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{where}: expected JSON, got invalid JSON ({error})") from None
    except RecursionError:
        raise ValueError(f"{where}: expected JSON nested at most {MAX_JSON_DEPTH} levels, got deeper") from None
    _check_depth(value, where)
    return value


def _check_depth(value: Any, where: str) -> None:
    level = [value]
    for _ in range(MAX_JSON_DEPTH):
        level = [child for item in level if isinstance(item, (list, dict))
                 for child in (item.values() if isinstance(item, dict) else item)]
        if not level:
            return
    raise ValueError(f"{where}: expected JSON nested at most {MAX_JSON_DEPTH} levels, got deeper")


def printable(text: str) -> str:
    """``text`` with every character a terminal would act on (escape sequences, carriage returns, bells...)
    written as its Python escape, so that a name read from a file cannot rewrite what a terminal shows.

    :param text: a message that may quote values read from files
    """
    return "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in text)
