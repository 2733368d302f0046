"""``realad annotate --from-run`` on records someone else wrote (issue 18, round 2).

A run record travels with its store, so a replay reads a file it did not write: its prompt paths
must not pick files of this machine to send to the server the record names (item 8), the record
itself must be a regular file of bounded size (item 11), and every field must have its type before
anything loads (item 15). Servers are the tests' own (tests/fixtures/hostile_server.py); nothing
here needs a model.
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from hostile_server import HostileServer
from PIL import Image
from typer.testing import CliRunner

from annotate.cli import app
from schemas.errors import RealadError

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def frames(tmp_path):
    root = tmp_path / "imgs"
    root.mkdir()
    Image.new("RGB", (32, 24), (10, 80, 200)).save(root / "f0.png")
    return root


def _record(tmp_path, config: dict, name: str = "r1") -> Path:
    """A run record as realad annotate writes it (``STORE/runs/<id>.json``), with ``config`` as given."""
    path = tmp_path / "records" / f"{name}.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps({"status": "finished", "config": config, "summary": {"run_id": name}}))
    return path


def _served(frames, tmp_path, url: str, tiny_encoder_dir, **fields) -> dict:
    return {"root": str(frames), "store": str(tmp_path / "store"), "model": None, "source": "folder",
            "backend": "openai", "backend_options": {"servers": [url], "max_retries": 0},
            "encoder": str(tiny_encoder_dir), **fields}


def _replay(path: Path, *flags: str):
    return CliRunner().invoke(app, ["annotate", "--from-run", str(path), "--quiet", *flags])


# ------------------------------------------------------------------ 8. prompt paths and servers of a replay


def test_a_replayed_prompt_path_outside_prompts_and_the_command_lines_prompt_dirs_is_refused(
        tmp_path, frames, tiny_encoder_dir):
    secret = tmp_path / "home" / "notes.txt"
    secret.parent.mkdir()
    secret.write_text("my bank PIN is 1234\n")
    with HostileServer() as srv:
        for fields in ({"strategy_prompt": "../" * 12 + "etc/passwd"}, {"strategy_prompt": str(secret)},
                       {"command_prompt": str(secret)}, {"prompt_dirs": [str(secret.parent)], "strategy_prompt": "notes"}):
            got = _replay(_record(tmp_path, _served(frames, tmp_path, srv.url, tiny_encoder_dir, **fields)))
            assert got.exit_code == 2 and got.output.count("\n") == 1, got.output
            assert "a replay reads prompts only from the package's prompts/ and a --prompt-dir given on the command line" \
                in got.output, got.output
        assert srv.received == {}  # refused before the server is asked anything
        # the same record replayed with the folder allowed on the command line runs
        record = _record(tmp_path, _served(frames, tmp_path, srv.url, tiny_encoder_dir, strategy_prompt=str(secret)))
        got = _replay(record, "--prompt-dir", str(secret.parent))
        assert got.exit_code == 0, got.output
        assert srv.received["POST /v1/chat/completions"] >= 2
        # a bundled prompt given by its path is the package's own: replayed as is
        bundled = REPO / "prompts" / "paper_strategy.txt"
        got = _replay(_record(tmp_path, _served(frames, tmp_path, srv.url, tiny_encoder_dir, strategy_prompt=str(bundled),
                                                resume=False)))
        assert got.exit_code == 0, got.output


def test_a_replay_names_the_servers_it_will_contact_before_it_contacts_them(tmp_path, frames, tiny_encoder_dir):
    with HostileServer() as srv, HostileServer() as other:
        record = _record(tmp_path, _served(frames, tmp_path, srv.url, tiny_encoder_dir))
        got = _replay(record)
        assert got.exit_code == 0, got.output
        assert f"replaying run r1: frames and prompts go to {srv.url} (the record's --server)" in got.output
        got = _replay(record, "--server", other.url, "--no-resume")
        assert got.exit_code == 0, got.output
        assert f"replaying run r1: frames and prompts go to {other.url} (--server)" in got.output


# ------------------------------------------------------------------ 11. the record is a bounded regular file


def _limit_memory() -> None:  # what a run that reads /dev/zero to the end meets instead of the machine's memory
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "annotate.cli", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=timeout, preexec_fn=_limit_memory)


@pytest.mark.parametrize("kind", ["fifo", "dev-zero", "folder", "too-big"])
def test_from_run_reads_only_a_regular_file_of_bounded_size(tmp_path, kind):
    path = tmp_path / "runs" / "r1.json"
    path.parent.mkdir()
    if kind == "fifo":
        os.mkfifo(path)  # nothing ever writes it: reading it would wait forever
    elif kind == "dev-zero":
        path.symlink_to("/dev/zero")
    elif kind == "folder":
        path.mkdir()
    else:
        with open(path, "wb") as f:
            f.write(b'{"status": "finished", "config": {"root": "')
            f.truncate(100 << 20)  # 100 MB, sparse
    got = _cli("annotate", "--from-run", str(path))
    assert got.returncode == 2, got.stderr[-2000:]
    assert got.stderr.count("\n") == 1 and got.stderr.startswith(f"error: --from-run {path}: "), got.stderr[-2000:]
    what = {"fifo": "a FIFO", "dev-zero": "a character device", "folder": "a folder", "too-big": "bytes, more than"}
    assert what[kind] in got.stderr


# ------------------------------------------------------------------ 15. typed fields, before anything loads


NAN = float("nan")


@pytest.mark.parametrize("field,value,named", [
    ("max_attempts", "5", "--max-attempts"),
    ("max_attempts", True, "--max-attempts"),
    ("batch_size", 2.5, "--batch-size"),
    ("batch_size", NAN, "--batch-size"),
    ("seed", "abc", "--seed"),
    ("limit", "3", "--limit"),
    ("resume", "no", "--resume"),
    ("skip_bad", 1, "--skip-bad"),
    ("root", 123, "ROOT"),
    ("store", None, "--store"),
    ("model", 7, "--model"),
    ("strategy_prompt", ["paper_strategy"], "--strategy-prompt"),
    ("prompt_dirs", "prompts", "--prompt-dir"),
    ("part", [0], "--part"),
    ("backend_options", "str", "backend_options"),
    ("source_options", [], "source_options"),
    ("backend_options.concurrency", "64", "--concurrency"),
    ("backend_options.request_timeout", "x", "--request-timeout"),
    ("backend_options.servers", "http://127.0.0.1:1/v1", "--server"),
    ("backend_options.temperature", NAN, "--temperature"),
    ("executor_options.workers", "x", "--workers"),
], ids=lambda v: repr(v)[:24])
def test_an_ill_typed_record_field_is_one_line_naming_it_before_anything_loads(tmp_path, frames, tiny_encoder_dir,
                                                                               field, value, named):
    from annotate.replay import replay_config

    with HostileServer() as srv:
        config = _served(frames, tmp_path, srv.url, tiny_encoder_dir)
        if field.startswith("executor_options."):
            config.update(executor="ray", executor_options={})
        head, _, key = field.partition(".")
        if key:
            config[head][key] = value
        else:
            config[field] = value
        record = _record(tmp_path, config)
        with pytest.raises(RealadError) as e:
            replay_config(record)
        got = _replay(record)
        assert srv.received == {}  # refused before any server was asked
    assert named in str(e.value) and "\n" not in str(e.value), str(e.value)
    assert got.exit_code == 2 and got.output.count("\n") == 1 and named in got.output, got.output
    assert not (tmp_path / "store").exists()  # no record left 'running': nothing was started


def test_a_record_nested_100k_deep_is_one_line(tmp_path):
    path = tmp_path / "r1.json"
    path.write_text('{"status": "finished", "config": {"root": "x"}, "summary": ' + "[" * 100_000 + "]" * 100_000 + "}")
    got = _replay(path)
    assert got.exit_code == 2 and got.output.count("\n") == 1 and "nested" in got.output, got.output
