"""Every command that writes a file the user names (issue 18, items 2, 3, 20): never inside a
store folder (the one read, or any other), never by renaming over a FIFO, a device or a link to
one, `-` is standard output, and a folder or a bad --top gets one line. Real CLI, real files,
real FIFOs and device nodes (made in tmp, never the system's)."""
from __future__ import annotations

import os
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from cli_checks import files_of, one_error_line
from store_rows import make_table, write_small_store
from typer.testing import CliRunner

from annotate.cli import app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[2]
DIM = 8




@pytest.fixture()
def stores(tmp_path) -> tuple[Path, Path, str, str]:
    """Store A with two annotation sets that disagree (for `eval --against-set`), and store B."""
    from store import StoreWriter, open_store

    a = write_small_store(tmp_path / "a", DIM)
    StoreWriter(a, embedding_dim=DIM, encoder_id="test/encoder", run_id="r2").write(
        make_table([f"k{i}" for i in range(16)], DIM, salt="other", model_id="model/B"))
    b = write_small_store(tmp_path / "b", DIM)
    with open_store(a) as st:
        set_a, set_b = (st.resolve_set(f"model_id = '{m}'") for m in ("test/model", "model/B"))
    return a, b, set_a, set_b


@pytest.fixture()
def demo_root(tmp_path) -> Path:
    from annotate.demo.run import write_demo_dataset

    root = tmp_path / "nuscenes"
    write_demo_dataset(root, 8)
    return root


def _commands(store: Path, set_a: str, set_b: str, out: Path, demo_root: Path) -> list[list[str]]:
    s = str(store)
    return [["query", s, "SELECT key FROM annotations", "--out", str(out)],
            ["export", s, "--format", "jsonl", "--out", str(out)],
            ["report", s, "--out", str(out), "--sample", "2"],
            ["eval", s, "--set", set_a, "--against-set", set_b, "--disagreements", str(out)],
            ["reference", str(demo_root), "--source", "nuscenes", "--out", str(out)]]


def test_no_command_writes_a_named_file_inside_any_store(stores, demo_root, tmp_path):
    a, b, set_a, set_b = stores
    shard = sorted((a / "shards").glob("*.parquet"))[0]
    link = tmp_path / "innocent"
    link.symlink_to(b / "shards")
    before = {a: files_of(a), b: files_of(b)}
    targets = [a / "manifest.json", shard, b / "manifest.json", b / "runs" / "new.parquet", link / "x.parquet"]
    for out in targets:
        for argv in _commands(a, set_a, set_b, out, demo_root):
            if argv[0] in ("eval", "reference") and out.suffix != ".parquet" and out.name != "manifest.json":
                continue
            if argv[0] in ("eval", "reference") and out.name == "manifest.json":
                argv = argv[:-1] + [str(out.with_suffix(".jsonl"))]  # an allowed suffix, inside the store
            line = one_error_line(runner.invoke(app, argv))
            assert "inside the store folder" in line, (argv, line)
    line = one_error_line(runner.invoke(app, ["eval", str(a), "--set", set_a, "--against-set", set_b,
                                               "--plots", str(a / "plots")]))
    assert "--plots" in line and "inside the store folder" in line, line
    assert {a: files_of(a), b: files_of(b)} == before and not (a / "plots").exists()
    ok = runner.invoke(app, ["query", str(a), "SELECT count(*) AS n FROM annotations", "--format", "csv"])
    assert ok.exit_code == 0 and ok.stdout == "n\n32\n", ok.output
    for argv in _commands(a, set_a, set_b, tmp_path / "fine.parquet", demo_root):  # outside every store: written
        if argv[0] in ("query", "report", "export"):
            argv[argv.index("--out") + 1] = str(tmp_path / f"fine-{argv[0]}.txt")
        result = runner.invoke(app, argv)
        assert result.exit_code == 0, (argv, result.output)


def _realad(*argv: str, cwd: Path | None = None, stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "from annotate.cli import main; main()", *argv], cwd=cwd, stdout=stdout,
                          stderr=subprocess.PIPE, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"})


def test_out_through_a_fifo_is_written_through_and_the_fifo_stays(stores, tmp_path):
    a = stores[0]
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(open(fifo, "rb").read()), daemon=True)
    reader.start()
    result = runner.invoke(app, ["query", str(a), "SELECT count(*) AS n FROM annotations", "--format", "csv",
                                 "--out", str(fifo)])
    assert result.exit_code == 0, result.output
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode), "the FIFO was replaced by a regular file"
    reader.join(30)
    assert got == [b"n\n32\n"]


def test_out_through_a_link_to_proc_self_fd_1_reaches_stdout_and_the_link_stays(stores, tmp_path):
    a = stores[0]
    link = tmp_path / "stdout"
    link.symlink_to("/proc/self/fd/1")  # what /dev/stdout is (only read here: the system's link is never written)
    assert os.path.realpath("/dev/stdout").startswith("/proc/") or os.readlink("/dev/stdout") == "/proc/self/fd/1"
    result = _realad("query", str(a), "SELECT count(*) AS n FROM annotations", "--format", "csv", "--out", str(link))
    assert result.returncode == 0, result.stderr
    assert link.is_symlink() and os.readlink(link) == "/proc/self/fd/1"
    assert result.stdout == "n\n32\n"
    dash = _realad("export", str(a), "--format", "jsonl", "--out", "-", cwd=tmp_path)
    assert dash.returncode == 0 and len(dash.stdout.splitlines()) == 32 and not (tmp_path / "-").exists(), dash.stderr


def test_a_character_device_is_written_through_never_replaced(stores, tmp_path):
    a = stores[0]
    full, null = tmp_path / "full", tmp_path / "null"
    try:  # device nodes of our own in tmp, with /dev/full's and /dev/null's numbers
        os.mknod(full, 0o600 | stat.S_IFCHR, os.makedev(1, 7))
        os.mknod(null, 0o600 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("making device nodes needs privileges this machine does not give")
    line = one_error_line(runner.invoke(app, ["query", str(a), "SELECT key FROM annotations", "--out", str(full)]))
    assert "No space left on device" in line, line
    ok = runner.invoke(app, ["export", str(a), "--format", "jsonl", "--out", str(null)])
    assert ok.exit_code == 0, ok.output
    assert stat.S_ISCHR(os.lstat(full).st_mode) and stat.S_ISCHR(os.lstat(null).st_mode)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


# -- item 20: report --out DIR, report --top -1 -----------------------------------------------------------

def test_report_out_a_folder_gets_one_line(stores, tmp_path):
    (tmp_path / "dir").mkdir()
    line = one_error_line(runner.invoke(app, ["report", str(stores[0]), "--out", str(tmp_path / "dir")]))
    assert "is a folder" in line and ".partial" not in line and "Errno" not in line, line


def test_a_negative_top_gets_one_line_naming_it(stores, tmp_path):
    a = stores[0]
    for argv in (["report", str(a), "--out", str(tmp_path / "r.html"), "--top", "-1"], ["stats", str(a), "--top", "-1"]):
        line = one_error_line(runner.invoke(app, argv))
        assert "--top" in line and "LIMIT" not in line, line
