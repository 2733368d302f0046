"""Shared test setup: no network, ever; the shared fixtures; the lanes a test's fixtures put it in.

The tests mirror the packages (tests/annotate/, tests/store/, tests/planner/, tests/schemas/,
tests/prompts/, tests/docs/ for the README and docs/ runners); what they share lives in
tests/fixtures/, which is put on ``sys.path`` here, so a test imports a helper by its name
(``from store_rows import make_table``, ``from serving import FaultProxy``) from any folder.
"""
import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

FIXTURES = Path(__file__).resolve().parent / "fixtures"
sys.path.insert(0, str(FIXTURES))

from lanes import marks_for  # noqa: E402

pytest_plugins = [
    "serving_fixtures",  # one real `transformers serve` and the demo dataset for the session; a server to kill
    "browser_fixtures",  # a real headless Chromium (Debian's, driven by playwright) for the page tests
    "tiny_models",  # tiny real VLMs and a second, tiny text encoder, built once per session
    "process_fixtures",  # SIGKILL, for the crash tests
    "devkit_fixtures",  # the official nuscenes-devkit
]


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Markers from the fixtures each test uses (tests/fixtures/lanes.py): `slow` and what it starts,
    before `-m` selects by them."""
    for item in items:
        for name in marks_for(item.fixturenames, [m.name for m in item.iter_markers()]):
            item.add_marker(getattr(pytest.mark, name))
