"""Shared fixtures: small synthetic datasets generated once per test session."""

from __future__ import annotations

import dataclasses
import os

import pytest
import torch

from dynflowdrive.config import WorldConfig
from dynflowdrive.data.synthetic.generate import generate_dataset

# two torch threads on the 2-core machine; one per process when pytest-xdist runs the modules in parallel
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)

# The default world, fewer scenes: statistics of the default config are checked on these.
DEFAULT_SUBSET = dataclasses.replace(WorldConfig(), train_scenes=10, val_scenes=2)
# A tiny world for format and reproducibility tests.
TINY = dataclasses.replace(WorldConfig(), train_scenes=1, val_scenes=1, scene_seconds=4.0, workers=1)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models run faster on one torch thread, above all on a shared machine (modules opt in)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def default_subset(tmp_path_factory: pytest.TempPathFactory):
    """Ten train and two val scenes of the default world config (seed 0)."""
    root = tmp_path_factory.mktemp("synthetic") / "default"
    generate_dataset(root, DEFAULT_SUBSET, seed=0, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory):
    """One 4-second train scene and one val scene (seed 0)."""
    root = tmp_path_factory.mktemp("synthetic") / "tiny"
    manifest = generate_dataset(root, TINY, seed=0, progress=False)
    return root, manifest
