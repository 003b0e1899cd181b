"""Shared test fixtures. `shared/` (paper, interchange spec, real drive) lies beside the repository clone."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"
REAL_DRIVE = SHARED / "data" / "wid-trial10"


@pytest.fixture(scope="session")
def real_drive() -> Path:
    """The real WID trial-10 drive (interchange layout), from ../shared beside the clone."""
    assert REAL_DRIVE.is_dir(), f"the real drive is missing: {REAL_DRIVE}"
    return REAL_DRIVE
