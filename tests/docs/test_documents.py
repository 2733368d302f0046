"""The README's and docs/'s promises, run: every `realad` command line and every Python block in them.

Real-use commands name paths on a user's machine (/data/nuscenes, /models/...); the test maps
them to fixtures of the same kind (a generated nuScenes / Bench2Drive layout, tiny real
Qwen2-VL / Qwen2.5-VL models, the MiniCPM-V 2.5 stand-in) and runs the rest of the line as
written, on the CPU. A command line that is not `realad` (the install, the test lanes, the
benchmarks, `vllm serve`, `ray start`, ...) must be listed in NOT_RUN with the reason no test
runs it here; the install, test, demo and benchmark blocks of the README are run by .ci/run.

Order: every `realad annotate` line of every document runs first (README first, then docs/ by
name: they write the stores the other lines read), then each document's other lines, in the
order they are written.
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
from lanes import lane
from PIL import Image

import schemas.annotation as annotation_schema

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"
#: every document: the README, then docs/*.md by name
ALL_DOCS = [README, *sorted((REPO / "docs").glob("*.md"))]
#: documents run by a test of their own, as written there (in their own folder, with their own
#: stand-ins), so not again here; parts of a document run elsewhere are marked by :data:`RUN_BY`
OWN_RUNNER = {"docs/planner.md": ("tests/planner/test_docs.py", "tests/docs/test_planner_doc.py")}
#: the documents whose commands and Python blocks this file runs
DOCS = [d for d in ALL_DOCS if str(d.relative_to(REPO)) not in OWN_RUNNER]
DOC_IDS = [str(d.relative_to(REPO)) for d in DOCS]
ALL_IDS = [str(d.relative_to(REPO)) for d in ALL_DOCS]

#: command lines no test runs here, by how they start, and why (each is still checked below: the
#: markers a pytest line selects exist, a bench line names a bench module, a served folder exists)
NOT_RUN = {
    "pip install": "the install: .ci/run runs the README's ci:install block from nothing",
    "python -m pytest": "a test lane: .ci/run runs the README's ci:test block (its -m markers are checked here)",
    "python -m bench.": "a benchmark: .ci/run runs the README's ci:bench block (quick forms; the full and GPU "
                        "forms take minutes to hours or need a GPU)",
    "vllm serve": "needs a GPU and vLLM's wheels, which these machines lack; the requests realad sends it are "
                  "checked against tests/fixtures/serving.py's vLLM double",
    "ray start": "starts a node of a Ray cluster; the cluster lines run here on the local Ray realad starts",
    "transformers serve": "the session's demo_server fixture starts this command, on a free port "
                          "(tests/fixtures/serving.py, TransformersServe), for every served line",
}


def doc_text(doc: Path) -> str:
    return doc.read_text()


def code_blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


#: A bash or Python block right after this marker is run by the test it names (its commands need what
#: that test makes first, e.g. a `realad demo` folder and reviewers at its page), not here.
RUN_BY = re.compile(r"<!-- run by (\S+) -->\n```(?:bash|python)\n.*?```", flags=re.S)


def command_lines(text: str) -> list[str]:
    """Command lines of a document's bash blocks (continuations joined, comments dropped), except the
    blocks another test runs (:data:`RUN_BY`)."""
    out = []
    for block in code_blocks(RUN_BY.sub("", text), "bash"):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                out.append(" ".join(line.split()))
    return out


def commands(text: str, prefix: str = "realad ") -> list[str]:
    return [c for c in command_lines(text) if c.startswith(prefix)]


def all_commands(prefix: str = "realad ") -> list[tuple[str, str]]:
    """(document, command) for every document, README first."""
    return [(doc_id, c) for doc, doc_id in zip(DOCS, DOC_IDS, strict=True) for c in commands(doc_text(doc), prefix)]


def test_the_column_table_in_docs_store_is_the_schema():
    assert annotation_schema.columns_markdown() in (REPO / "docs" / "store.md").read_text()


def test_readme_has_the_ci_blocks_and_ci_reads_them():
    ci = (REPO / ".ci" / "run").read_text()
    readme = README.read_text()
    for name in ("install", "test", "demo", "bench"):
        assert f"<!-- ci:{name} -->" in readme
        assert f"readme_block {name}" in ci
    assert "pytest" in readme.split("<!-- ci:test -->")[1].split("```")[1]


def _registered_markers() -> set[str]:
    import tomllib

    ini = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    return {m.split(":")[0].strip() for m in ini["markers"]}


def test_documents_with_a_runner_of_their_own_have_it():
    for doc, runners in OWN_RUNNER.items():
        for runner in runners:
            assert (REPO / runner).is_file() and doc in (REPO / runner).read_text(), (doc, runner)
    for doc in ALL_DOCS:  # and the blocks run by a test of their own
        for runner in re.findall(r"<!-- run by (\S+) -->", doc_text(doc)):
            name = str(doc.relative_to(REPO))
            assert (REPO / runner).is_file() and name in (REPO / runner).read_text(), (name, runner)


@pytest.mark.parametrize("doc", ALL_DOCS, ids=ALL_IDS)
def test_every_command_line_is_run_or_says_why_not(doc):
    """A command that is not `realad` is in NOT_RUN, and what can be checked of it without running it is."""
    markers = _registered_markers()
    for line in command_lines(doc_text(doc)):
        if line.startswith("realad "):
            continue
        why = [reason for start, reason in NOT_RUN.items() if line.startswith(start)]
        assert why, f"{doc.name}: no test runs `{line}`: run it in tests/docs/test_documents.py or add it to NOT_RUN with why"
        argv = shlex.split(line)
        if line.startswith("python -m pytest") and "-m" in argv[3:]:
            expr = argv[argv.index("-m", 3) + 1]
            names = set(re.findall(r"[A-Za-z_]\w*", expr)) - {"and", "or", "not"}
            assert names <= markers, f"{doc.name}: `{line}` selects unregistered markers {names - markers}"
        if line.startswith("python -m bench."):
            module = argv[2]
            assert (REPO / (module.replace(".", "/") + ".py")).is_file(), f"{doc.name}: no module {module}"
        if line.startswith("transformers serve"):
            assert (REPO / argv[2]).is_dir(), f"{doc.name}: `{line}` serves a folder that is not in the repo"


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


@pytest.mark.parametrize("doc", ALL_DOCS, ids=ALL_IDS)
def test_links_and_paths_lead_somewhere(doc):
    """Every relative link names a file (and a heading) that exists; every repo path in backticks exists."""
    text = doc_text(doc)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, anchor = target.partition("#")
        linked = (doc.parent / path).resolve() if path else doc
        assert linked.exists(), f"{doc.name}: link to {target}: no such file"
        if anchor:
            headings = re.findall(r"^#+ (.+)$", linked.read_text(), flags=re.M)
            assert anchor in {_anchor(h) for h in headings}, f"{doc.name}: link to {target}: no such heading"
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    for path in re.findall(r"`((?:annotate|store|schemas|prompts|bench|tests|docs)/[\w./*-]*)`", prose):
        assert list(REPO.glob(path.rstrip("/"))), f"{doc.name}: `{path}` is not in the repo"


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


#: The API key the several-servers lines read from $VLLM_API_KEY; their servers check it.
README_API_KEY = "sk-readme-0123456789"


@pytest.fixture(scope="module")
def readme_servers(demo_server, demo_nuscenes):
    """The other servers the serving lines name, live on 127.0.0.1: the session's real
    `transformers serve` of the demo model behind key-checking proxies (the several-servers line
    with --api-key-env), and for constrained mode, which transformers serve cannot do, the vLLM
    test double of tests/fixtures/serving.py (it answers 422 to a field vLLM would not take)."""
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
def user_files(tmp_path_factory, tiny_vlm):
    """Stand-ins for the datasets and models at the places the documents name."""
    from standins import write_minicpm_v25_standin
    from tiny_encoder import build_tiny_encoder

    from annotate.demo.nuscenes_layout import write_nuscenes_layout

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
        "/models/Qwen2.5-VL-7B-Instruct": tiny_vlm("qwen2_5_vl", seed=0),
        "/models/Qwen2-VL-2B-Instruct": tiny_vlm("qwen2_vl", seed=0),
        "/models/MiniCPM-Llama3-V-2_5": str(write_minicpm_v25_standin(base / "m" / "minicpm")),
        # a second text encoder of another size than the default (for `realad embed`)
        "/models/all-mpnet-base-v2": str(build_tiny_encoder(base / "m" / "all-mpnet-base-v2")),
        "/data/": str(base / "out") + "/",
        "/shared/": str(base / "shared") + "/",
    }


@pytest.fixture(scope="module")
def world(user_files, demo_server, readme_servers):
    """The user's machine: datasets and models (user_files), and servers at the addresses the
    documents name (a served model: the session's real `transformers serve` of the demo model,
    tests/fixtures/serving_fixtures.py)."""
    return {
        **user_files,
        "http://127.0.0.1:8000/v1": demo_server.url,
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
    """The run record a line calls RUN_ID: the newest in that store (an earlier line wrote it)."""
    records = sorted(Path(path).parent.glob("*.json"), key=lambda p: p.stat().st_mtime)
    assert records, f"no run record in {Path(path).parent}: a document replays a run no earlier line made"
    return str(records[-1])


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", VLLM_API_KEY=README_API_KEY)
    return subprocess.run([sys.executable, "-m", "annotate.cli", *argv[1:]], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=600)


@pytest.fixture(scope="module")
@lane("slow", "ray")  # the cluster lines start a local Ray (their servers: demo_server, through world)
def annotated(world, readme_servers, tmp_path_factory):
    """Every `realad annotate` line of every document, run in order: (the first store, one of its keys, cwd)."""
    cwd = tmp_path_factory.mktemp("docs-cwd")
    cmds = [(d, c) for d, c in all_commands("realad annotate")]
    assert cmds, "no document shows an annotate command"
    stores: list[str] = []
    for doc_id, cmd in cmds:
        argv = _substitute(cmd, world, None, None)
        r = _run(argv, cwd)
        assert r.returncode == 0, f"{doc_id}: {cmd}\n{r.stderr[-2000:]}"
        if "--store" in argv:  # a --from-run line writes to its record's store
            stores.append(argv[argv.index("--store") + 1])
    import store as store_pkg

    with store_pkg.open_store(stores[0]) as st:
        key = st.sql("SELECT key FROM annotations ORDER BY key LIMIT 1").column("key")[0].as_py()
    return stores[0], key, cwd


def test_every_annotate_line_runs_and_reaches_its_servers(annotated, readme_servers):
    assert len(all_commands()) >= 10
    # the serving lines reached their servers: both key-checked nodes, and vLLM's constrained dialect
    assert all(n.forwarded > 0 and n.unauthorized == 0 for n in readme_servers["nodes"])
    assert any("structured_outputs" in b for b in readme_servers["vllm"].bodies)
    assert readme_servers["vllm"].rejected == []


@pytest.mark.parametrize("doc", DOCS, ids=DOC_IDS)
def test_every_other_realad_command_runs(doc, world, annotated):
    store, key, cwd = annotated
    cmds = [c for c in commands(doc_text(doc)) if not c.startswith(("realad annotate", "realad demo"))]
    # `realad demo` runs in CI (ci:demo) and in tests/annotate/test_demo.py
    for cmd in cmds:
        argv = _substitute(cmd, world, store, key)
        r = _run(argv, cwd)
        assert r.returncode == 0, f"{doc.name}: {cmd}\n{r.stderr[-2000:]}"
        assert r.stdout.strip() or (cwd / argv[-1]).exists(), f"{doc.name}: {cmd} printed nothing"


@pytest.fixture(scope="module")
@lane("slow")  # a real annotate run, then each block in a fresh interpreter (torch, a DataLoader with workers)
def snippet_store(user_files, tmp_path_factory):
    """A store made by a real annotate run (one constrained set), for the Python blocks."""
    tmp = tmp_path_factory.mktemp("snippets")
    store = tmp / "readme-store"  # not "store": with an editable install, cwd/store would shadow the package
    argv = ["realad", "annotate", user_files["/data/nuscenes"], "--source", "nuscenes", "--version", "v1.0-trainval",
            "--model", user_files["/models/Qwen2-VL-2B-Instruct"], "--store", str(store), "--command-mode",
            "constrained", "--device", "cpu", "--max-new-tokens", "8", "--max-attempts", "1", "--quiet"]
    r = _run(argv, tmp)
    assert r.returncode == 0, r.stderr
    return store


@pytest.mark.parametrize("doc", DOCS, ids=DOC_IDS)
def test_every_python_block_runs(doc, user_files, snippet_store, tmp_path):
    """The dataloader / memory-buffer / reference / eval examples run against a store made by a real annotate run."""
    for code in code_blocks(RUN_BY.sub("", doc_text(doc)), "python"):
        code = code.replace('"/data/realad-store"', repr(str(snippet_store)))
        code = code.replace('"/data/nuscenes"', repr(user_files["/data/nuscenes"]))
        env = dict(os.environ, HF_HUB_OFFLINE="1", REALAD_README_STORE=str(snippet_store))
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env,
                           timeout=600)
        assert r.returncode == 0, f"{doc.name}: block failed:\n{code}\n{r.stderr[-3000:]}"


def test_the_readme_and_docs_show_python_and_realad_commands():
    assert code_blocks(README.read_text(), "python"), "the README shows no Python API example"
    assert sum(len(code_blocks(doc_text(d), "python")) for d in DOCS) >= 6
