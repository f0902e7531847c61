"""Phantoms with known anatomy: the parametric torso, CT + label import, DRRs and projected ground truth.

`torso` builds a seeded parametric torso (its shape toolkit is `fluorotwin.phantom.shapes`); `Phantom`
wraps any CT and TotalSegmentator-style label map (`Phantom.from_volumes`, `Phantom.from_nifti`);
`random_views` draws realistic C-arm acquisition sequences around a phantom's anatomy and
`render_views` gives them images (`fluorotwin.phantom.sessions`); `fluorotwin.phantom.render` holds the
DRR and mask-projection ray casters.

Importing this package loads numpy and torch only (scipy, nibabel and numba are imported by the
functions that need them).
"""

from .phantom import Phantom
from .sessions import random_views, render_views
from .torso import LABEL_IDS, torso

__all__ = ["LABEL_IDS", "Phantom", "random_views", "render_views", "torso"]
