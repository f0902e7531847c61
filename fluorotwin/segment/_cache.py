"""Thread-safe bounded caches and collision-free cache keys for the segmenters (private).

A key names *what was computed from*, never a label of it: two views that share a `view_id` but differ in
camera or pixels must not share cached ground truth, embeddings or logits.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

import numpy as np
import torch

from ..geometry.camera import Camera

V = TypeVar("V")


class LRUCache(Generic[V]):
    """A least-recently-used mapping of at most `maxsize` entries; every operation holds one lock.

    `get_or_compute` computes outside the lock, so two threads that miss the same key may both compute it
    (the values are deterministic, the second store is a no-op in effect) but never block each other on a
    slow computation.
    """

    def __init__(self, maxsize: int) -> None:
        self.maxsize = maxsize
        self._data: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)

    def get_or_compute(self, key: Hashable, compute: Callable[[], V]) -> V:
        """The cached value of `key`, or `compute()` stored under it (nothing is stored when maxsize is 0)."""
        with self._lock:
            if key in self._data:
                self._data.move_to_end(key)
                return self._data[key]
        value = compute()
        if self.maxsize > 0:
            with self._lock:
                self._data[key] = value
                self._data.move_to_end(key)
                while len(self._data) > self.maxsize:
                    self._data.popitem(last=False)
        return value

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


def camera_key(camera: Camera) -> tuple:
    """The exact identity of a camera: dtype, the bytes of K and camera_from_world, and the image size."""
    k = camera.intrinsic.detach().cpu().contiguous()
    e = camera.camera_from_world.detach().cpu().contiguous()
    return (str(k.dtype), k.numpy().tobytes(), e.numpy().tobytes(), camera.image_size)


def array_key(array: np.ndarray | torch.Tensor) -> tuple:
    """The exact identity of an array's content: dtype, shape and a 128-bit BLAKE2b digest of its bytes."""
    a = array.detach().cpu().contiguous().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
    a = np.ascontiguousarray(a)
    return (str(a.dtype), a.shape, hashlib.blake2b(a.tobytes(), digest_size=16).digest())
