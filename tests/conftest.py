"""Fixtures the unit and the integration tests share.

Shared data sets are found beside the repository (``../shared``, as the project lays them out), never by an
absolute path; a test that needs one is skipped, saying which, where it is absent.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from rws.testing.live import Pipeline

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
BENCHES = Path(__file__).resolve().parents[1] / "benches"


def _shared(relative: str) -> str:
    path = SHARED / relative
    if not path.is_dir():
        pytest.skip(f"shared data {relative} not found at {path} (the repository's ../shared)")
    return str(path)


@pytest.fixture(scope="session")
def load_bench():
    """A loader of one of benches/' scripts as a module (they are scripts, not a package), by file stem."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, BENCHES / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    return load


@pytest.fixture(scope="session")
def core50_sample() -> str:
    """The 90 real CORe50 frames of ../shared/data/core50-sample."""
    return _shared("data/core50-sample")


@pytest.fixture(scope="session")
def fruits360() -> str:
    """The real development set ../shared/data/fruits360-rgbd (Washington RGB-D Object layout)."""
    return _shared("data/fruits360-rgbd")


@pytest.fixture
def pipeline(tmp_path):
    """A live pipeline of real processes around a router on a free loopback port; stopped when the test ends."""
    p = Pipeline(str(tmp_path))
    yield p
    p.close()
