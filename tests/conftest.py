"""Shared fixtures: strict JAX, paths to the real networks."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
COLORADO_DIR = SHARED / "data" / "colorado_springs"
COLORADO_NET = COLORADO_DIR / "colorado_springs.net.xml.gz"
COLORADO_ROUTES = COLORADO_DIR / "colorado_springs_1000s.rou.xml.gz"


@pytest.fixture(scope="session")
def colorado_net_path() -> Path:
    if not COLORADO_NET.exists():
        pytest.skip(f"Colorado Springs network not found at {COLORADO_NET}")
    return COLORADO_NET


@pytest.fixture(scope="session")
def colorado_network(colorado_net_path):
    from sumo_shell.network import load_network

    return load_network(colorado_net_path)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_kernels():
    """Drops every compiled kernel after each test module.

    XLA:CPU maps each compiled kernel into memory pages of its own (three
    mappings per kernel, ~400-1,300 per forecaster fit); one process holding
    every kernel the whole suite compiles passed Linux's default limit of
    65,530 mappings (``vm.max_map_count``) and died with a segmentation fault
    inside JAX's compilation cache. Modules seldom share kernels, so little is
    compiled twice.
    """
    yield
    jax.clear_caches()
