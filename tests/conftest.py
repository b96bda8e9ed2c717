import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


@pytest.fixture
def tiny_shot(tmp_path):
    """A config file: the 5 × 5 hanging sheet of ``models.sheet_shot`` named "tiny"."""
    from models import sheet_shot

    path = tmp_path / "tiny.yaml"
    path.write_text(sheet_shot("tiny", 5))
    return path
