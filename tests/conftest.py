"""Shared fixtures: one runtime for the session, seeded generators per test."""

import numpy as np
import pytest

from clnerf.runtime import get_runtime, has_fp64

DTYPES = ["float64", "float32"]


@pytest.fixture(scope="session")
def rt():
    return get_runtime()


@pytest.fixture(params=DTYPES)
def dtype(request, rt):
    if request.param == "float64" and not has_fp64(rt.device):
        pytest.skip(f"{rt.device.name} has no float64")
    return np.dtype(request.param)


@pytest.fixture
def rng(request):
    """A generator seeded from the test's id: reproducible per case, distinct
    across cases (each parametrisation draws fresh inputs)."""
    import zlib

    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)
