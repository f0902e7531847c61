"""Fixtures of the segmenter tests."""

import pytest

from fluorotwin.views import View

from .spheres import SpherePhantom, make_views


@pytest.fixture
def phantom() -> SpherePhantom:
    return SpherePhantom()


@pytest.fixture
def views() -> list[View]:
    return make_views()
