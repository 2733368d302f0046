"""The README's promises, run: every `realad` command line and every Python snippet in it.

Real-use commands name paths on a user's machine (/data/nuscenes, /models/...); the test maps
them to fixtures of the same kind (a generated nuScenes / Bench2Drive layout, tiny real
Qwen2-VL / Qwen2.5-VL models, the MiniCPM-V 2.5 stand-in) and runs the rest of the line as
written, on the CPU. The install, test, demo and benchmark commands are run by .ci/run.
"""
import gzip
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

import schemas.annotation as annotation_schema

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def code_blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def commands(prefix: str = "realad ") -> list[str]:
    """Command lines of the README's bash blocks (continuations joined, comments dropped)."""
    out = []
    for block in code_blocks("bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line.startswith(prefix):
                out.append(" ".join(line.split()))
    return out


def test_readme_column_table_is_the_schema():
    assert annotation_schema.columns_markdown() in README


def test_readme_has_the_ci_blocks_and_ci_reads_them():
    ci = (REPO / ".ci" / "run").read_text()
    for name in ("install", "test", "demo"):
        assert f"<!-- ci:{name} -->" in README
        assert f"readme_block {name}" in ci
    assert "pytest" in README.split("<!-- ci:test -->")[1].split("```")[1]


def _write_b2d(root: Path) -> None:
    for clip in ("Accident_Town03_Route101_Weather23", "ParkingExit_Town12_Route922_Weather12"):
        for i in range(3):
            anno = root / "v1" / clip / "anno" / f"{i:05d}.json.gz"
            img = root / "v1" / clip / "camera" / "rgb_front" / f"{i:05d}.jpg"
            anno.parent.mkdir(parents=True, exist_ok=True)
            img.parent.mkdir(parents=True, exist_ok=True)
            with gzip.open(anno, "wt") as f:
                json.dump({"x": float(i), "y": 0.0, "theta": 0.0, "speed": 3.0, "command_near": 4}, f)
            Image.new("RGB", (64, 36), (30 * i, 90, 160)).save(img, "JPEG")


#: The API key the README's several-servers line reads from $VLLM_API_KEY; its servers check it.
README_API_KEY = "sk-readme-0123456789"


@pytest.fixture(scope="module")
def readme_servers(demo_server, demo_nuscenes):
    """The other servers the README's serving lines name, live on 127.0.0.1: the session's real
    `transformers serve` of the demo model behind key-checking proxies (the several-servers line
    with --api-key-env), and for constrained mode, which transformers serve cannot do, the vLLM
    test double of tests/serving.py (it answers 422 to a field vLLM would not take)."""
    from serving import FaultProxy, RecordingServer

    node1 = FaultProxy(demo_server.url, api_key=README_API_KEY).start()
    node2 = FaultProxy(demo_server.url, api_key=README_API_KEY).start()
    vllm = RecordingServer("vllm").start()
    yield {"http://127.0.0.1:8001/v1": demo_server.url, "http://gpu-node-1:8000/v1": node1.url,
           "http://gpu-node-2:8000/v1": node2.url, "realad-demo/nuscenes": str(demo_nuscenes[0]),
           "constrained": vllm.url, "vllm": vllm, "nodes": (node1, node2)}
    for srv in (node1, node2, vllm):
        srv.go_down()


@pytest.fixture(scope="module")
def world(tmp_path_factory, demo_server, readme_servers):
    """Stand-ins for a user's machine: datasets, models and servers at the places the README names
    (a served model: the session's real `transformers serve` of the demo model, tests/serving_fixtures.py)."""
    from standins import write_minicpm_v25_standin
    from tiny_encoder import build_tiny_encoder

    from annotate.demo.nuscenes_layout import write_nuscenes_layout
    from annotate.demo.tiny import build_tiny_vlm

    base = tmp_path_factory.mktemp("world")
    scenes = [[Image.new("RGB", (64, 36), (20 * j + 60 * s, 120, 80)) for j in range(3)] for s in range(2)]
    write_nuscenes_layout(base / "nuscenes", scenes, version="v1.0-trainval")
    _write_b2d(base / "b2d")
    folder = base / "images" / "cam"
    folder.mkdir(parents=True)
    for i in range(3):
        Image.new("RGB", (64, 36), (i * 70, 30, 200)).save(folder / f"{i}.png")
    return {
        "/data/nuscenes": str(base / "nuscenes"),
        "/data/Bench2Drive-base": str(base / "b2d"),
        "/data/images": str(base / "images"),
        "/models/Qwen2.5-VL-7B-Instruct": str(build_tiny_vlm(base / "m" / "qwen25", arch="qwen2_5_vl")),
        "/models/Qwen2-VL-2B-Instruct": str(build_tiny_vlm(base / "m" / "qwen2", arch="qwen2_vl")),
        "/models/MiniCPM-Llama3-V-2_5": str(write_minicpm_v25_standin(base / "m" / "minicpm")),
        # a second text encoder of another size than the default (for `realad embed`)
        "/models/all-mpnet-base-v2": str(build_tiny_encoder(base / "m" / "all-mpnet-base-v2")),
        "http://127.0.0.1:8000/v1": demo_server.url,
        "/data/": str(base / "out") + "/",
        "/shared/": str(base / "shared") + "/",
        **{k: v for k, v in readme_servers.items() if k.startswith(("http", "realad-demo/"))},
        "constrained-server": readme_servers["constrained"],
    }


def _substitute(cmd: str, world: dict, store: str | None, key: str | None) -> list[str]:
    if "--backend openai" in cmd and "--command-mode constrained" in cmd:  # transformers serve cannot
        cmd = cmd.replace("http://127.0.0.1:8000/v1", world["constrained-server"])
    for user_path, here in world.items():
        cmd = cmd.replace(user_path, here)
    cmd = cmd.replace("--device cuda", "--device cpu").replace("--dtype bfloat16", "--dtype float32")
    cmd = cmd.replace("${SLURM_ARRAY_TASK_ID}", "0").replace("${SLURM_ARRAY_TASK_COUNT}", "2")
    if "--executor ray" in cmd:  # the cluster lines: a local Ray of this machine's 2 CPUs, 2 CPU workers
        cmd = re.sub(r"--workers \d+", "--workers 2", cmd)
        cmd = re.sub(r"--gpus-per-worker [\d.]+", "--gpus-per-worker 0", cmd)
        cmd = re.sub(r" --cpus-per-worker [\d.]+", "", cmd) + " --cpus-per-worker 0.5"
    argv = shlex.split(cmd)
    argv = [store if a in ("STORE", "realad-demo/store") and store else a for a in argv]
    argv = [key if a == "KEY" and key else a for a in argv]
    argv = [_newest_record(a) if a.endswith("/runs/RUN_ID.json") else a for a in argv]  # --from-run lines
    if argv[1] == "annotate":
        argv += ["--max-new-tokens", "8", "--max-attempts", "2", "--quiet"]
    return argv


def _newest_record(path: str) -> str:
    """The run record a README line calls RUN_ID: the newest in that store (an earlier line wrote it)."""
    records = sorted(Path(path).parent.glob("*.json"), key=lambda p: p.stat().st_mtime)
    assert records, f"no run record in {Path(path).parent}: the README replays a run no earlier line made"
    return str(records[-1])


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", VLLM_API_KEY=README_API_KEY)
    return subprocess.run([sys.executable, "-m", "annotate.cli", *argv[1:]], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600)


def test_every_realad_command_in_the_readme_runs(world, readme_servers, tmp_path):
    cmds = [c for c in commands() if not c.startswith("realad demo")]  # the demo runs in CI and test_demo
    assert len(cmds) >= 10, cmds
    stores: list[str] = []
    for cmd in [c for c in cmds if c.startswith("realad annotate")]:
        argv = _substitute(cmd, world, None, None)
        r = _run(argv, tmp_path)
        assert r.returncode == 0, f"{cmd}\n{r.stderr[-2000:]}"
        if "--store" in argv:  # a --from-run line writes to its record's store
            stores.append(argv[argv.index("--store") + 1])
    assert stores, "the README shows no annotate command"
    # the serving lines reached their servers: both key-checked nodes, and vLLM's constrained dialect
    assert all(n.forwarded > 0 and n.unauthorized == 0 for n in readme_servers["nodes"])
    assert any("structured_outputs" in b for b in readme_servers["vllm"].bodies)
    assert readme_servers["vllm"].rejected == []
    store = stores[0]
    import store as store_pkg

    with store_pkg.open_store(store) as st:
        key = st.sql("SELECT key FROM annotations ORDER BY key LIMIT 1").column("key")[0].as_py()
    for cmd in [c for c in cmds if not c.startswith("realad annotate")]:
        argv = _substitute(cmd, world, store, key)
        r = _run(argv, tmp_path)
        assert r.returncode == 0, f"{cmd}\n{r.stderr[-2000:]}"
        assert r.stdout.strip() or (tmp_path / argv[-1]).exists(), f"{cmd} printed nothing"


def test_every_python_snippet_in_the_readme_runs(world, tmp_path):
    """The dataloader / memory-buffer examples run against a store made by a real annotate run."""
    snippets = code_blocks("python")
    assert snippets, "the README shows no Python API example"
    store = tmp_path / "readme-store"  # not "store": with an editable install, cwd/store would shadow the package
    argv = ["realad", "annotate", world["/data/nuscenes"], "--source", "nuscenes", "--version", "v1.0-trainval",
            "--model", world["/models/Qwen2-VL-2B-Instruct"], "--store", str(store), "--command-mode", "constrained",
            "--device", "cpu", "--max-new-tokens", "8", "--max-attempts", "1", "--quiet"]
    r = _run(argv, tmp_path)
    assert r.returncode == 0, r.stderr
    for code in snippets:
        code = code.replace('"/data/realad-store"', repr(str(store)))
        code = code.replace('"/data/nuscenes"', repr(world["/data/nuscenes"]))
        env = dict(os.environ, HF_HUB_OFFLINE="1", REALAD_README_STORE=str(store))
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                           timeout=600)
        assert r.returncode == 0, f"snippet failed:\n{code}\n{r.stderr[-3000:]}"
