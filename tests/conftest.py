from pathlib import Path

import pytest

LMO = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo"


@pytest.fixture(scope="session")
def lmo() -> Path:
    """The real LM-O data beside the repository; the test is skipped when it is absent."""
    if not (LMO / "models" / "models_info.json").is_file():
        pytest.skip(f"real LM-O data not found at {LMO}")
    return LMO
