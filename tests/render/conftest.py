"""Fixtures for the renderer tests: quiet Warp, CPU device, a seeded generator."""

import numpy as np
import pytest
import warp as wp

wp.config.quiet = True


@pytest.fixture
def rng():
    return np.random.default_rng(20200701)
