"""Shared test fixtures: the openpi reference data lives in ../shared/fixtures."""

import os
import pathlib

import numpy as np
import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
FIXTURES = pathlib.Path(os.environ.get("RAVEL_FIXTURES", REPO_ROOT.parent / "shared" / "fixtures"))
PI05_DUMMY = FIXTURES / "openpi_pi05_dummy"


@pytest.fixture(scope="session")
def fixture_dir() -> pathlib.Path:
    if not PI05_DUMMY.is_dir():
        raise FileNotFoundError(
            f"openpi fixture not found at {PI05_DUMMY}; set RAVEL_FIXTURES to the folder that holds it"
        )
    return PI05_DUMMY


@pytest.fixture(scope="session")
def reference(fixture_dir) -> dict[str, np.ndarray]:
    with np.load(fixture_dir / "reference.npz") as data:
        return {key: data[key] for key in data.files}
