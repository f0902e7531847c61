"""A small sphere phantom segmented once for the evaluation's tests (`build_scene`)."""

import pytest
import torch

from fluorotwin.estimators import PAPER, FusionConfig
from fluorotwin.evaluate import build_scene
from fluorotwin.segment import OracleSegmenter
from tests.segment.spheres import GridSpheres, make_views

PROMPTS = ["liver", "lower lumbar vertebrae", "L4"]
CONFIGS = (PAPER, FusionConfig("mean", rule="mean"), FusionConfig("vote1", rule="vote", quorum=1.0),
           FusionConfig("cons", weight="consensus", gamma=2.0, trim=0.1))


@pytest.fixture(autouse=True)
def single_threaded_torch():
    # The protocol's workers run torch single-threaded; so do these in-process tests. On a shared 2-core
    # machine torch's second thread makes every small reduction of the twin's post-processing wait for
    # it (milliseconds each, a test of many twins by tens of seconds).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="package")
def setup():
    phantom = GridSpheres(spacing=6.0, extent=240.0)
    views = make_views(8, 48)
    oracle = OracleSegmenter(phantom, severity=0.8, seed=2, output_size=(32, 32))
    scene = build_scene(phantom, views, PROMPTS, oracle)
    return phantom, views, oracle, scene


@pytest.fixture(scope="package")
def truths(setup):
    return [setup[0].mask(p) for p in PROMPTS]
