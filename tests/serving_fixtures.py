"""Session fixtures for the serving tests (imported by ``conftest.py``, so one server serves the run).

- ``demo_server``: one real ``transformers serve`` of the bundled demo model for the whole test
  session (starting one costs ~15 s of the 2 CPU cores, so every test that only needs a healthy
  server shares it; tests that kill a server start their own).
- ``server_to_kill``: a real ``transformers serve`` of its own, for a test that SIGKILLs it
  (``.kill()``), stopped after the test whatever happened.
- ``demo_nuscenes``: 12 generated demo frames (2 scenes) in the nuScenes v1.0-mini layout, the
  same writer ``realad demo`` uses; read-only, shared.
"""
from __future__ import annotations

import pytest
from serving import TransformersServe

from tests.fixtures.lanes import lane


@pytest.fixture(scope="session")
@lane("slow", "serving")
def demo_server(tmp_path_factory):
    srv = TransformersServe(log_path=tmp_path_factory.mktemp("serve") / "transformers-serve.log")
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture()
@lane("slow", "serving", "crash")
def server_to_kill(tmp_path):
    srv = TransformersServe(log_path=tmp_path / "victim.log").start()
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="session")
def demo_nuscenes(tmp_path_factory):
    from annotate.demo.run import write_demo_dataset

    root = tmp_path_factory.mktemp("demo-nuscenes") / "nuscenes"
    keys = write_demo_dataset(root, 12)
    return root, sorted(keys)
