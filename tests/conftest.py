from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest

# A suite started in the background of a non-interactive shell (`bash .ci/run &`) inherits
# SIGINT ignored, and an ignored signal stays ignored across exec: every `ncs run` a test
# starts would then ignore the Ctrl-C the test sends it. With a handler here, they start with
# the default.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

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
