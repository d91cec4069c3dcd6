import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JOBS = ROOT / "jobs"

os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture
def tiny_task_text() -> str:
    return (JOBS / "four_rooms_tiny.toml").read_text()
