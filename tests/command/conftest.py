"""Fixtures shared by the command tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def default_transcriber():
    """What `fluorotwin command --speech` builds: `PocketSphinxTranscriber()`, no arguments (its language
    model is the shipped examples, the training split of the typed corpus). Skipped without pocketsphinx."""
    pytest.importorskip("pocketsphinx")
    from fluorotwin.command.speech import PocketSphinxTranscriber

    return PocketSphinxTranscriber()
