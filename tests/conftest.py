"""Shared test setup: no network, ever."""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

# a real headless Chromium (Debian's, driven by playwright) for the page tests (tests/browser_fixtures.py)
from browser_fixtures import browser  # noqa: E402,F401

# a real `transformers serve` and the demo dataset, shared by the whole session (tests/serving_fixtures.py)
from serving_fixtures import demo_nuscenes, demo_server  # noqa: E402,F401

# a second, tiny text encoder (another size than the default), built offline (tests/tiny_encoder.py)
from tiny_encoder import tiny_encoder_dir, tiny_encoder_st  # noqa: E402,F401
