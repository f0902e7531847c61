"""Phantoms with known anatomy: the parametric torso, CT + label import, DRRs and projected ground truth.

`torso` builds a seeded parametric torso; `Phantom` wraps any CT and TotalSegmentator-style label map
(`Phantom.from_volumes`, `Phantom.from_nifti`); `random_views` draws realistic C-arm acquisition
sequences around a phantom's anatomy.
"""

from .phantom import Phantom
from .torso import LABEL_IDS, torso
from .views import random_views

__all__ = ["LABEL_IDS", "Phantom", "random_views", "torso"]
