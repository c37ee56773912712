"""Fixtures shared by the synthetic-world sensor tests: the tiny town and its ray caster."""

from __future__ import annotations

import pytest

from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.tiny import tiny_town


@pytest.fixture(scope="module")
def town():
    return tiny_town()


@pytest.fixture(scope="module")
def caster(town):
    return SceneCaster(town)
