"""Test setup: 8 fake CPU devices (set before jax is imported) and the shared reference data."""

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = Path(os.environ.get("EMMA_SHARED_DIR", REPO_ROOT.parent / "shared"))
GOLDEN_DIR = SHARED_DIR / "golden"
FIXTURES_DIR = SHARED_DIR / "fixtures" / "emma-policy"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED_DIR.is_dir():
        raise FileNotFoundError(f"reference data not found at {SHARED_DIR}; set EMMA_SHARED_DIR")
    return SHARED_DIR


@pytest.fixture(scope="session")
def golden_dir(shared_dir) -> Path:
    return GOLDEN_DIR


@pytest.fixture(scope="session")
def fixtures_dir(shared_dir) -> Path:
    return FIXTURES_DIR
