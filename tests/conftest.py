"""Shared test setup: no network, ever; the shared fixtures; the lanes a test's fixtures put it in."""
import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

# a real headless Chromium (Debian's, driven by playwright) for the page tests (tests/browser_fixtures.py)
from browser_fixtures import browser  # noqa: E402,F401

# a real `transformers serve` and the demo dataset, shared by the whole session (tests/serving_fixtures.py)
from serving_fixtures import demo_nuscenes, demo_server, server_to_kill  # noqa: E402,F401

# a second, tiny text encoder (another size than the default), built offline (tests/tiny_encoder.py)
from tiny_encoder import tiny_encoder_dir, tiny_encoder_st  # noqa: E402,F401

from tests.fixtures.lanes import marks_for  # noqa: E402

pytest_plugins = [
    "tests.fixtures.processes",  # SIGKILL, for the crash tests
    "tests.fixtures.devkit",  # the official nuscenes-devkit
]


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Markers from the fixtures each test uses (tests/fixtures/lanes.py): `slow` and what it starts,
    before `-m` selects by them."""
    for item in items:
        for name in marks_for(item.fixturenames):
            item.add_marker(getattr(pytest.mark, name))
