"""Input validation shared by the geometry constructors.

Public entry points call these so that a bad argument fails at the boundary with a message that names
it, the expectation and what came, instead of deep inside a torch kernel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def as_tensor(
    value: object,
    name: str,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Convert `value` to a floating tensor (a copy is never needed: callers never mutate it).

    Integer inputs become float64; floating tensors keep their dtype unless `dtype` is given.
    """
    if isinstance(value, torch.Tensor):
        tensor = value
    elif isinstance(value, np.ndarray | Sequence | float | int | np.floating | np.integer):
        try:
            tensor = torch.as_tensor(np.asarray(value, dtype=np.float64))
        except (TypeError, ValueError) as error:
            raise TypeError(f"{name}: expected an array of numbers, got {value!r}") from error
    else:
        raise TypeError(f"{name}: expected a tensor, array or sequence of numbers, got {type(value).__name__}")
    if tensor.dtype == torch.bool or tensor.is_complex():
        raise TypeError(f"{name}: expected a real floating tensor, got dtype {tensor.dtype}")
    if not tensor.is_floating_point():
        tensor = tensor.to(torch.float64)
    if dtype is not None or device is not None:
        tensor = tensor.to(device=device, dtype=dtype)
    return tensor


def check_shape(tensor: torch.Tensor, name: str, trailing: tuple[int, ...], what: str) -> None:
    """Raise unless `tensor.shape` ends with `trailing` (leading batch dims allowed)."""
    n = len(trailing)
    if tensor.ndim < n or tuple(tensor.shape[tensor.ndim - n :]) != trailing:
        raise ValueError(f"{name}: expected shape (..., {', '.join(map(str, trailing))}) {what}, "
                         f"got {tuple(tensor.shape)}")


def check_finite(tensor: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")


def check_image_size(image_size: object, name: str = "image_size") -> tuple[int, int]:
    """Validate an (H, W) pair of positive integers."""
    try:
        values = tuple(image_size)  # type: ignore[arg-type]
    except TypeError as error:
        raise TypeError(f"{name}: expected a pair (H, W) of positive integers, got {image_size!r}") from error
    if len(values) != 2:
        raise ValueError(f"{name}: expected a pair (H, W) of positive integers, got {image_size!r}")
    out = []
    for v in values:
        if isinstance(v, bool) or not float(v).is_integer() or int(v) <= 0:
            raise ValueError(f"{name}: expected a pair (H, W) of positive integers, got {image_size!r}")
        out.append(int(v))
    return out[0], out[1]
