from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture
def paper_path() -> Path:
    return SCENARIOS / "paper.toml"


@pytest.fixture
def rr_path() -> Path:
    return SCENARIOS / "round-robin.toml"
