"""One source of defaults and checks, and replaying a run from its record (`realad annotate --from-run`).

The CLI's defaults and help texts come from the config dataclasses; the dataclasses check their
values, so the Python API, the CLI and a replayed record refuse a bad value with the same line. A run
killed mid-way and replayed from its record with no other flag finishes the set, every frame once.
"""
import dataclasses
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from PIL import Image

import store
from annotate.backends import BackendError, BackendOptions
from annotate.backends.openai import ServedOptions
from annotate.cli import app
from annotate.cli.annotate import ANNOTATE_FIELDS
from annotate.cli.fields import field_default, field_docs, undocumented
from annotate.config import RayOptions
from annotate.engine import AnnotateConfig, AnnotateError
from annotate.replay import read_run_config, replay_config

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", COLUMNS="250")
CLASSES = {"": AnnotateConfig, "backend_options": ServedOptions, "executor_options": RayOptions}


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "annotate.cli", *args], capture_output=True, text=True,
                          env=ENV, cwd=REPO, **kw)


@pytest.fixture(scope="module")
def tiny_model(tiny_vlm):
    return tiny_vlm("qwen2_vl", seed=3)


@pytest.fixture()
def frames(tmp_path):
    root = tmp_path / "imgs"
    root.mkdir()
    for i in range(10):
        Image.new("RGB", (64, 64), (i * 20, 50, 200 - i * 10)).save(root / f"f{i:02d}.png")
    return root


def _annotate_params():
    cmd = typer.main.get_command(app).commands["annotate"]
    return {p.name: p for p in cmd.params}


def test_every_config_field_is_documented():
    for cls in (AnnotateConfig, BackendOptions, ServedOptions, RayOptions):
        assert undocumented(cls) == [], cls.__name__


def test_cli_defaults_and_help_are_the_dataclasses():
    params = _annotate_params()
    checked = 0
    for name, path in ANNOTATE_FIELDS.items():
        head, _, key = path.partition(".")
        cls = CLASSES.get(head if key else "")
        field = key or head
        if cls is None or field not in cls.__dataclass_fields__ or name in ("model", "store_dir", "root", "source"):
            continue  # source options are the sources' own; root, store, model and source the CLI asks for
        p = params[name]
        default = field_default(cls, field)
        expected = list(default) or None if isinstance(default, tuple) else default
        assert p.default == expected, (name, p.default, expected)
        assert p.help == field_docs(cls)[field], name
        checked += 1
    assert checked >= 35
    # and the rendered help shows them: `--max-attempts ... [default: 5]` etc.
    r = _cli("annotate", "--help")
    assert r.returncode == 0, r.stderr
    text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", r.stdout).split())
    for flag, cls, field in (("--max-attempts", AnnotateConfig, "max_attempts"), ("--batch-size", AnnotateConfig, "batch_size"),
                             ("--frames-per-shard", AnnotateConfig, "frames_per_shard"),
                             ("--temperature", BackendOptions, "temperature"), ("--top-p", BackendOptions, "top_p"),
                             ("--max-new-tokens", BackendOptions, "max_new_tokens"), ("--device", BackendOptions, "device"),
                             ("--concurrency", ServedOptions, "concurrency"),
                             ("--cpus-per-worker", RayOptions, "cpus_per_worker")):
        seg = text[text.index(flag + " "):]
        seg = seg[: seg.index("[default:") + 40]
        assert f"[default: {field_default(cls, field)}]" in seg, (flag, seg)
    assert "--part,--shard" in text.replace(" ", "") or "--part --shard" in text


@pytest.mark.parametrize("flags,kw,message", [
    (["--max-attempts", "0"], {"max_attempts": 0}, "--max-attempts must be >= 1, got 0"),
    (["--batch-size", "0"], {"batch_size": 0}, "--batch-size must be >= 1, got 0"),
    (["--temperature", "0"], {"backend_options": {"temperature": 0.0}},
     "--temperature must be > 0 (regenerations sample), got 0.0"),
    (["--part", "5/2"], {"part": (5, 2)}, "--part 5/2: need 0 <= i < N"),
    (["--frames-per-shard", "0"], {"frames_per_shard": 0}, "--frames-per-shard must be >= 1, got 0"),
])
def test_python_cli_and_replay_refuse_with_the_same_line(tmp_path, frames, flags, kw, message):
    base = dict(root=str(frames), store=str(tmp_path / "st"), model="demo", source="folder")
    with pytest.raises((AnnotateError, BackendError)) as info:
        AnnotateConfig(**base, **kw)
    assert str(info.value) == message
    r = _cli("annotate", str(frames), "--source", "folder", "--model", "demo", "--store", str(tmp_path / "st"), *flags)
    assert r.returncode == 2 and r.stderr.strip() == f"error: {message}", r.stderr
    # a record whose config holds the bad value (hand-edited) is refused the same way
    good = dataclasses.asdict(AnnotateConfig(**base))
    for k, v in kw.items():
        good[k] = dict(good[k], **v) if isinstance(v, dict) else (list(v) if isinstance(v, tuple) else v)
    rec = tmp_path / "runs" / "r1.json"
    rec.parent.mkdir()
    rec.write_text(json.dumps({"status": "finished", "config": good, "summary": {"run_id": "r1"}}))
    with pytest.raises((AnnotateError, BackendError)) as info:
        replay_config(rec)
    assert str(info.value) == message
    r = _cli("annotate", "--from-run", str(rec))
    assert r.returncode == 2 and r.stderr.strip() == f"error: {message}", r.stderr


def test_served_flags_with_another_backend_and_missing_args_are_refused(tmp_path, frames):
    r = _cli("annotate", str(frames), "--source", "folder", "--model", "demo", "--store", str(tmp_path / "st"),
             "--concurrency", "8")
    assert r.returncode == 2 and "--concurrency: for --backend openai" in r.stderr, r.stderr
    r = _cli("annotate", "--source", "folder", "--model", "demo", "--store", str(tmp_path / "st"))
    assert r.returncode == 2 and "ROOT is required (or --from-run" in r.stderr, r.stderr
    r = _cli("annotate", "--from-run", str(tmp_path / "runs" / "nope.json"))
    assert r.returncode == 2 and "no such run record" in r.stderr, r.stderr


def test_an_old_record_saying_shard_is_read_as_part(tmp_path, frames):
    config = dataclasses.asdict(AnnotateConfig(root=str(frames), store=str(tmp_path / "st"), model="demo"))
    config.pop("part")
    config["shard"] = [1, 4]
    config["run_id"] = "old"
    rec = tmp_path / "old.json"
    rec.write_text(json.dumps({"status": "running", "config": config, "summary": {"run_id": "old"}}))
    run_id, kwargs = read_run_config(rec)
    assert run_id == "old" and kwargs["part"] == (1, 4) and "run_id" not in kwargs
    cfg, provenance = replay_config(rec, {"limit": 3, "backend_options.device": "cpu"})
    assert cfg.part == (1, 4) and cfg.limit == 3 and cfg.backend_options["device"] == "cpu"
    assert provenance == {"replayed_from": "old", "overrides": ["backend_options.device", "limit"]}
    config["bogus"] = 1
    rec.write_text(json.dumps({"config": config}))
    with pytest.raises(AnnotateError, match="unknown config field.*bogus"):
        read_run_config(rec)


def _manifest_rows(st: Path) -> int:
    try:
        return sum(s["rows"] for s in json.loads((st / "manifest.json").read_text())["shards"])
    except (OSError, ValueError, KeyError):
        return 0


def _records(st: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((st / "runs").glob("*.json"))]


def test_sigkilled_run_replayed_from_its_record_finishes_every_frame_once(tmp_path, frames, tiny_model, sigkill):
    st = tmp_path / "store"
    args = ["annotate", str(frames), "--source", "folder", "--model", tiny_model, "--store", str(st), "--device", "cpu",
            "--max-new-tokens", "16", "--max-attempts", "2", "--batch-size", "2", "--frames-per-shard", "2", "--seed", "7",
            "--quiet"]
    proc = subprocess.Popen([sys.executable, "-m", "annotate.cli", *args], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while _manifest_rows(st) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    sigkill(proc.pid)
    proc.wait()
    assert 2 <= _manifest_rows(st) < 10
    (killed,) = _records(st)
    assert killed["status"] == "running"
    record_path = st / "runs" / f"{killed['summary']['run_id']}.json"

    r = _cli("annotate", "--from-run", str(record_path), "--quiet")  # nothing else: the record says it all
    assert r.returncode == 0, r.stderr
    with store.open_store(st) as opened:
        rows = opened.sql("SELECT key, run_id, strategy_attempts, strategy_seeds FROM annotations_all").to_pylist()
    assert sorted(row["key"] for row in rows) == [f"f{i:02d}" for i in range(10)]  # every frame, exactly once
    assert len({row["run_id"] for row in rows}) == 2
    assert all(row["strategy_attempts"] == 2 for row in rows)  # --max-attempts 2 came from the record
    new = next(rec for rec in _records(st) if rec["summary"]["run_id"] != killed["summary"]["run_id"])
    assert new["status"] == "finished" and new["replayed_from"] == killed["summary"]["run_id"]
    assert new["overrides"] == []
    kept = {k: v for k, v in new["config"].items() if k not in ("run_id", "progress")}
    assert kept == {k: v for k, v in killed["config"].items() if k not in ("run_id", "progress")}

    # a flag beside --from-run overrides that field, and the record says which
    r = _cli("annotate", "--from-run", str(record_path), "--quiet", "--no-resume", "--limit", "1", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["processed"] == 1
    third = [rec for rec in _records(st) if rec.get("overrides")]
    assert len(third) == 1 and third[0]["overrides"] == ["limit", "resume"]
    assert third[0]["config"]["limit"] == 1 and third[0]["config"]["resume"] is False


def test_exit_2_means_our_check_refused_and_a_stray_library_error_is_not_one(tmp_path, frames, monkeypatch):
    from typer.testing import CliRunner

    import annotate.engine
    from schemas.errors import RealadError

    (tmp_path / "file").write_text("x")
    args = ["annotate", str(frames), "--source", "folder", "--model", "demo", "--quiet"]
    # the store cannot be created (its parent is a file): our check, one line, exit 2
    r = CliRunner().invoke(app, [*args, "--store", str(tmp_path / "file" / "st")])
    assert r.exit_code == 2 and r.stderr.startswith("error: ") and "Not a directory" in r.stderr, r.output
    assert all(issubclass(c, RealadError) for c in (AnnotateError, BackendError))

    def library_bug(cfg, **kw):
        raise ValueError("an unexpected value deep in a library")

    monkeypatch.setattr(annotate.engine, "run_annotate", library_bug)  # a failure no check of ours names
    r = CliRunner().invoke(app, [*args, "--store", str(tmp_path / "st")])
    assert r.exit_code == 1 and isinstance(r.exception, ValueError), r.output  # a traceback, not "error: ..."
