"""`realad annotate --executor ray`: a real local Ray (one start for the module, fractional CPUs for the
actors), the bundled demo model and the demo dataset (tests/fixtures/serving_fixtures.py).

Ray against local (same rows but run_id and created_at, regenerations included); a worker process
SIGKILLed mid-run, then every frame exactly once; a frame that keeps killing its worker, stored with
an error after bounded retries while the rest of its task is annotated; the driver SIGKILLed, then
a rerun; Ray missing; a bad --ray-address; Ray flags without --executor ray.
"""
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from lanes import lane  # noqa: E402

import store  # noqa: E402 - only once Ray is known to be there
from annotate.engine import AnnotateConfig, run_annotate  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
#: short answers make the command prompt fail and regenerate with seeds (the runs stay quick)
GEN = {"max_new_tokens": 8, "device": "cpu"}
ATTEMPTS = 2
WORKER_TITLE = b"MapBatches(AnnotateWorker)"


@pytest.fixture(scope="module")
@lane("slow", "ray")
def ray_cluster():
    """A local Ray for the module: this process is its first driver, CLI runs attach to its address."""
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()  # stops the raylet, GCS and workers this process started


def _cfg(root, store_dir, **kw) -> AnnotateConfig:
    base = {"root": str(root), "store": str(store_dir), "model": "demo", "source": "nuscenes",
            "source_options": {"version": "v1.0-mini"}, "backend_options": dict(GEN), "max_attempts": ATTEMPTS,
            "progress": False, "batch_size": 4}
    base.update(kw)
    return AnnotateConfig(**base)


def _rows(store_dir) -> dict[str, dict]:
    with store.open_store(str(store_dir)) as st:
        t = st.sql("SELECT * FROM annotations ORDER BY key")
    return {r["key"]: r for r in t.to_pylist()}


def _stored_keys(store_dir) -> list[str]:
    """Every stored row's key, duplicates included (not the newest-wins view)."""
    import pyarrow.parquet as pq

    manifest = json.loads((Path(store_dir) / "manifest.json").read_text())
    keys: list[str] = []
    for shard in manifest["shards"]:
        keys += pq.read_table(Path(store_dir) / shard["file"], columns=["key"]).column("key").to_pylist()
    return keys


@pytest.fixture(scope="module")
def local_store(demo_nuscenes, tmp_path_factory):
    root, _ = demo_nuscenes
    out = tmp_path_factory.mktemp("ray-local") / "store"
    run_annotate(_cfg(root, out))
    return out


def _cli(*args, env=None, **kw) -> subprocess.Popen:
    e = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", **(env or {}))
    return subprocess.Popen([sys.executable, "-m", "annotate.cli", "annotate", *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e, cwd=REPO, **kw)


def _ray_args(root, store_dir, address, *extra):
    return [root, "--source", "nuscenes", "--version", "v1.0-mini", "--model", "demo", "--store", store_dir,
            "--device", "cpu", "--max-new-tokens", GEN["max_new_tokens"], "--max-attempts", ATTEMPTS,
            "--batch-size", 4, "--quiet", "--executor", "ray", "--ray-address", address, "--workers", 2,
            "--cpus-per-worker", 0.5, *extra]


def _busy_workers() -> list[int]:
    """Pids of Ray actor processes of our worker class that are running a task right now."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if WORKER_TITLE in cmd and b".submit" in cmd:
                pids.append(int(d.name))
    return pids


def test_ray_stores_the_rows_a_local_run_stores(ray_cluster, demo_nuscenes, local_store, tmp_path):
    from annotate.executors.ray import RayExecutor

    root, keys = demo_nuscenes
    out = tmp_path / "ray"
    summary = run_annotate(_cfg(root, out), executor=RayExecutor(workers=2, cpus_per_worker=0.5, frames_per_task=3))
    assert summary.processed == len(keys) and summary.regenerations > 0  # seeded regenerations were compared too
    local, remote = _rows(local_store), _rows(out)
    assert sorted(remote) == sorted(local) == keys
    for key in keys:
        a, b = dict(local[key]), dict(remote[key])
        ea, eb = a.pop("strategy_embedding"), b.pop("strategy_embedding")
        for r in (a, b):
            r.pop("run_id"), r.pop("created_at")
        assert a == b, key
        assert (ea is None) == (eb is None)
        if ea is not None:  # embedded in another process, in batches of other sizes
            np.testing.assert_allclose(ea, eb, atol=1e-5)
    record = json.loads((out / "runs" / f"{summary.run_id}.json").read_text())
    ex = record["executor"]
    assert ex["name"] == "ray" and ex["workers"] == 2 and ex["frames_per_task"] == 3
    assert sum(w["frames"] for w in ex["worker_processes"].values()) == len(keys)
    assert record["backend"]["backend"] == "hf" and record["status"] == "finished"


def test_a_worker_sigkilled_mid_run_is_replaced_and_every_frame_is_stored_once(ray_cluster, demo_nuscenes,
                                                                             local_store, tmp_path, sigkill):
    root, keys = demo_nuscenes
    out = tmp_path / "store"
    proc = _cli(*_ray_args(root, out, ray_cluster, "--frames-per-task", 2))
    killed = None
    deadline = time.monotonic() + 400
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        busy = _busy_workers()
        if busy:
            sigkill(busy[0])  # mid-task: its frames are redone by the replacement
            killed = busy[0]
        time.sleep(0.2)
    _, stderr = proc.communicate(timeout=500)
    assert killed is not None, f"no busy worker seen\n{stderr[-2000:]}"
    assert proc.returncode == 0, stderr[-3000:]
    stored = _stored_keys(out)
    assert sorted(stored) == keys  # every frame, each exactly once
    local, remote = _rows(local_store), _rows(out)
    for key in keys:
        for col in ("strategy_text", "strategy_raw", "command_raw", "command_seeds", "direction", "speed"):
            assert remote[key][col] == local[key][col], (key, col)
    (record,) = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    assert record["status"] == "finished"
    assert len(record["executor"]["worker_processes"]) >= 2  # the killed worker's replacement reported too


@pytest.fixture()
@lane("slow", "ray", "crash")
def killing_worker():
    """``killing_worker(key)``: a worker class whose process SIGKILLs itself on that frame (tests/fixtures/ray_faults.py)."""
    import ray_faults

    ray.cloudpickle.register_pickle_by_value(ray_faults)  # the workers cannot import the tests folder
    return ray_faults.killing_worker


def test_a_frame_that_keeps_killing_its_worker_gets_an_error_row_and_its_task_mates_are_annotated(
        ray_cluster, demo_nuscenes, local_store, tmp_path, killing_worker):
    from annotate.executors.ray import RayExecutor
    from annotate.sources import open_source

    root, _ = demo_nuscenes
    frames = [f.key for f in open_source("nuscenes", str(root), version="v1.0-mini").frames()][:6]  # what --limit 6 takes
    killer = frames[1]
    out = tmp_path / "store"
    cfg = _cfg(root, out, limit=6)
    ex = RayExecutor(workers=1, cpus_per_worker=0.5, frames_per_task=3, task_retries=1,
                     worker_class=killing_worker(killer))
    summary = run_annotate(cfg, executor=ex)
    rows = _rows(out)
    assert summary.processed == 6 and len(rows) == 6 and sorted(_stored_keys(out)) == sorted(rows)
    assert "died on this frame" in rows[killer]["error"] and not rows[killer]["strategy_raw"]
    local = _rows(local_store)
    for key in set(rows) - {killer}:
        assert rows[key]["error"] is None and rows[key]["strategy_raw"] == local[key]["strategy_raw"], key
    (record,) = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    assert record["executor"]["frames_lost"] == 1 and record["executor"]["frames_sent_alone"] == 3


def test_the_driver_sigkilled_then_rerun_stores_every_frame_once(ray_cluster, demo_nuscenes, tmp_path, sigkill):
    root, keys = demo_nuscenes
    out = tmp_path / "store"
    args = _ray_args(root, out, ray_cluster, "--frames-per-task", 2, "--frames-per-shard", 2)
    proc = _cli(*args)
    manifest = out / "manifest.json"
    deadline = time.monotonic() + 400
    while proc.poll() is None and time.monotonic() < deadline:
        if manifest.exists() and json.loads(manifest.read_text())["shards"]:
            break
        time.sleep(0.1)
    assert proc.poll() is None, "the run ended before it could be killed: " + proc.communicate()[1][-2000:]
    sigkill(proc.pid)
    proc.communicate()
    first = len(_stored_keys(out))
    assert 0 < first < len(keys)
    rerun = _cli(*args)
    _, stderr = rerun.communicate(timeout=500)
    assert rerun.returncode == 0, stderr[-3000:]
    assert sorted(_stored_keys(out)) == keys
    statuses = sorted(json.loads(p.read_text())["status"] for p in (out / "runs").glob("*.json"))
    assert statuses == ["finished", "running"]  # the killed run's record says it never finished


def test_a_served_backend_runs_on_the_workers_and_its_requests_are_counted_once(ray_cluster, demo_nuscenes,
                                                                               demo_server, tmp_path):
    """--backend openai on Ray workers against the session's real `transformers serve` of the demo
    model: each worker sends its share of --concurrency; the run counts every request once."""
    from annotate.executors.ray import RayExecutor

    root, _ = demo_nuscenes
    out = tmp_path / "served"
    cfg = _cfg(root, out, model=None, backend="openai", limit=4,
               backend_options={"servers": (demo_server.url,), "concurrency": 4, "max_new_tokens": 8})
    summary = run_annotate(cfg, executor=RayExecutor(workers=2, cpus_per_worker=0.5, frames_per_task=2))
    rows = _rows(out)
    assert len(rows) == 4 and all(r["error"] is None for r in rows.values())
    requests = sum(r["strategy_attempts"] + r["command_attempts"] for r in rows.values())
    assert summary.backend_stats["servers"][demo_server.url]["answered"] == requests
    record = json.loads((out / "runs" / f"{summary.run_id}.json").read_text())
    assert record["backend"]["server_kind"] == "transformers" and record["backend"]["concurrency"] == 4
    assert record["summary"]["backend_stats"] == summary.backend_stats


def test_a_worker_whose_model_gives_another_set_stops_the_run_in_one_line(ray_cluster, demo_nuscenes, tmp_path):
    import ray_faults

    from annotate.engine import AnnotateError
    from annotate.executors.ray import RayExecutor

    ray.cloudpickle.register_pickle_by_value(ray_faults)
    root, _ = demo_nuscenes
    ex = RayExecutor(workers=1, cpus_per_worker=0.5, worker_class=ray_faults.OtherModelWorker)
    with pytest.raises(AnnotateError, match="the Ray workers failed: .*gives annotation set .*same --model files") as e:
        run_annotate(_cfg(root, tmp_path / "store", limit=2), executor=ex)
    assert "\n" not in str(e.value)
    assert not list((tmp_path / "store").rglob("*.parquet"))  # nothing stored under a set the workers do not make


def _one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr[-2000:]
    return lines[0]


def test_executor_ray_without_ray_exits_2_naming_the_install_command(demo_nuscenes, tmp_path):
    """Ray hidden by an import hook in the child process, as on an install without the extra."""
    root, _ = demo_nuscenes
    hook = tmp_path / "noray"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(
        "import sys\n"
        "class _NoRay:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'ray' or name.startswith('ray.'):\n"
        "            raise ModuleNotFoundError(\"No module named 'ray'\", name='ray')\n"
        "sys.meta_path.insert(0, _NoRay())\n")
    proc = _cli(root, "--source", "nuscenes", "--version", "v1.0-mini", "--model", "demo", "--store",
                tmp_path / "s", "--executor", "ray", "--quiet",
                env={"PYTHONPATH": os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")])})
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 2
    assert 'pip install "realad-annotate[ray]"' in _one_error_line(stderr)
    assert not (tmp_path / "s").exists()  # refused before the store was touched


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.ray  # Ray tries the address it is given until it gives up
def test_a_bad_ray_address_exits_2_in_one_line(demo_nuscenes, tmp_path):
    root, _ = demo_nuscenes
    port = _free_port()
    common = [root, "--source", "nuscenes", "--version", "v1.0-mini", "--model", "demo", "--quiet"]
    for address, says in ((f"127.0.0.1:{port}", "no Ray head answers there"), ("nonsense", "expected HOST:PORT")):
        proc = _cli(*common, "--store", tmp_path / address.replace(":", "_"), "--executor", "ray",
                    "--ray-address", address)
        _, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 2, stderr[-2000:]
        line = _one_error_line(stderr)
        assert address in line and says in line
    proc = _cli(*common, "--store", tmp_path / "local", "--workers", 2, "--ray-address", f"127.0.0.1:{port}")
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 2 and "--executor ray" in _one_error_line(stderr)


@pytest.mark.parametrize("flag", ["--ray-address", "RAY_ADDRESS"])
def test_a_password_in_a_ray_address_is_refused_and_never_shown(demo_nuscenes, tmp_path, flag):
    # Ray reads no user info from an address, and the run record would keep it: refused before any
    # connection, with the address redacted, whether the flag or the environment gave it
    root, _ = demo_nuscenes
    address = "ray://alice:SECRET-PW@127.0.0.1:10001"
    args = [root, "--source", "nuscenes", "--version", "v1.0-mini", "--model", "demo", "--quiet",
            "--store", tmp_path / "store", "--executor", "ray"]
    if flag == "--ray-address":
        proc = _cli(*args, "--ray-address", address)
    else:
        proc = _cli(*args, env={"RAY_ADDRESS": address})
    out, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 2, stderr[-2000:]
    line = _one_error_line(stderr)
    assert f"{flag} ray://***@127.0.0.1:10001" in line and "user name or password" in line
    assert "SECRET" not in out + stderr and "alice" not in out + stderr
    assert not (tmp_path / "store" / "runs").exists()


def test_redact_url_hides_user_info_of_every_ray_address_form():
    from annotate.backends.openai import redact_url as redact_address

    assert redact_address("ray://u:p@h:10001") == "ray://***@h:10001"
    assert redact_address("u:p@10.0.0.1:6379") == "***@10.0.0.1:6379"
    assert redact_address("10.0.0.1:6379") == "10.0.0.1:6379" and redact_address("auto") == "auto"


def test_worker_backend_counters_are_summed_as_deltas():
    from annotate.executors.ray import _add_into, _numeric_delta

    total: dict = {}
    before = {"servers": {"u": {"answered": 2, "failed": 0, "kind": "vllm"}}}
    now = {"servers": {"u": {"answered": 5, "failed": 1, "kind": "vllm"}}}
    _add_into(total, _numeric_delta(now, before))
    _add_into(total, _numeric_delta({"servers": {"u": {"answered": 1, "failed": 0, "kind": "vllm"}}}, {}))
    assert total == {"servers": {"u": {"answered": 4, "failed": 1, "kind": "vllm"}}}


@pytest.mark.parametrize("options, says", [({"workers": 0}, "--workers must be >= 1"),
                                           ({"gpus_per_worker": -0.5}, "--gpus-per-worker must be >= 0"),
                                           ({"cpus_per_worker": 0}, "--cpus-per-worker must be > 0"),
                                           ({"frames_per_task": 0}, "--frames-per-task must be >= 1")])
def test_ray_options_out_of_range_are_refused_naming_the_flag(options, says):
    from annotate.config import RayOptions
    from annotate.engine import AnnotateError

    with pytest.raises(AnnotateError, match=says):
        RayOptions(**options)
