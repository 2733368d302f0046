"""Where a command may write what the user names (issue 18, items 2, 3, 18): never inside a store
folder, never by renaming over a FIFO, a device or a link to one, and `realad embed --out` never
into an unrelated store or into its own source. Real files, real FIFOs, real CLI."""
from __future__ import annotations

import os
import threading

import pytest
from cli_checks import files_of, one_error_line
from store_rows import make_table, write_small_store
from typer.testing import CliRunner

from annotate.cli import app
from store import StoreWriter
from store.encoder import encoder_id_for

runner = CliRunner()




# -- item 18: realad embed --out an unrelated store, or a folder inside the source ----------------------------

def test_embed_out_refuses_an_unrelated_store_and_folders_inside_stores(tmp_path, tiny_encoder_dir):  # noqa: F811
    src = write_small_store(tmp_path / "src")
    other = tmp_path / "other"  # an annotation store by the very encoder embed would use
    enc_id = encoder_id_for(str(tiny_encoder_dir))
    from tiny_encoder import load_sentence_transformer

    dim = load_sentence_transformer(tiny_encoder_dir).get_embedding_dimension()
    StoreWriter(other, embedding_dim=dim, encoder_id=enc_id, run_id="annotate-1").write(
        make_table(["o1", "o2"], dim, encoder_id=enc_id))
    before_src, before_other = files_of(src), files_of(other)
    for out, says in ((other, "is another store"), (src / "shards" / "nested", "inside the source store"),
                      (src / "new", "inside the source store"), (other / "sub", "inside the store folder")):
        line = one_error_line(runner.invoke(app, ["embed", str(src), "--encoder", str(tiny_encoder_dir), "--out", str(out),
                                                   "--quiet"]))
        assert says in line, (out, line)
    assert files_of(src) == before_src and files_of(other) == before_other
    assert not (src / "shards" / "nested").exists() and not (other / "sub").exists()
    out = tmp_path / "new"  # a new folder, then the same again (resume), still work
    for _ in range(2):
        ok = runner.invoke(app, ["embed", str(src), "--encoder", str(tiny_encoder_dir), "--out", str(out), "--quiet"])
        assert ok.exit_code == 0, ok.output
    line = one_error_line(runner.invoke(app, ["embed", str(other), "--encoder", str(tiny_encoder_dir), "--out", str(out),
                                               "--quiet"]))
    assert f"made it from {src.resolve()}" in line, line  # a re-embedding of another source


# -- items 2, 3: the one output check and writer ---------------------------------------------------------------

def test_check_output_refuses_every_path_inside_any_store(tmp_path):
    from store.outputs import OutputPathError, check_output, store_holding

    a, b = write_small_store(tmp_path / "a"), write_small_store(tmp_path / "b")
    (tmp_path / "plain").mkdir()
    link = tmp_path / "plain" / "link"
    link.symlink_to(b / "shards")
    shard = sorted((a / "shards").glob("*.parquet"))[0]
    for out in (a / "manifest.json", shard, a / "runs" / "x.json", a / "new.html", b / "manifest.json",
                link / "x.parquet", tmp_path / "plain" / ".." / "a" / "x"):
        with pytest.raises(OutputPathError, match="inside the store folder"):
            check_output(out, "--out", stores=[a])
    assert store_holding(shard) == a.resolve() and store_holding(tmp_path / "plain" / "x") is None
    check_output(tmp_path / "plain" / "report.html", "--out", stores=[a])
    with pytest.raises(OutputPathError, match="is a folder; name a file in it"):
        check_output(tmp_path / "plain", "--out")


def test_write_output_writes_through_a_fifo_and_a_link_to_one(tmp_path):
    from store.outputs import write_output

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "link-to-fifo"
    link.symlink_to(fifo)
    for target in (fifo, link):
        got: list[bytes] = []
        reader = threading.Thread(target=lambda: got.append(open(fifo, "rb").read()))
        reader.start()
        write_output(target, lambda fh: fh.write(b"hello\n"))
        reader.join(10)
        assert got == [b"hello\n"]
        assert fifo.is_fifo() and link.is_symlink() and os.readlink(link) == str(fifo)


def test_write_output_replaces_a_regular_file_through_its_link_and_keeps_the_link(tmp_path):
    from store.outputs import write_output

    real = tmp_path / "real.txt"
    real.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    write_output(link, lambda fh: fh.write(b"new"))
    assert link.is_symlink() and real.read_text() == "new"
    write_output(tmp_path / "sub" / "fresh.txt", lambda fh: fh.write(b"x"))
    assert (tmp_path / "sub" / "fresh.txt").read_text() == "x"
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".partial")]


def test_dev_stdout_style_links_are_written_through(tmp_path, capfd):
    """A link to /proc/self/fd/1 (what /dev/stdout is) stays a link and the bytes reach fd 1."""
    from store.outputs import write_output

    link = tmp_path / "stdout-link"
    link.symlink_to("/proc/self/fd/1")
    write_output(link, lambda fh: fh.write(b"through fd 1\n"))
    assert link.is_symlink() and "through fd 1" in capfd.readouterr().out
    write_output("-", lambda fh: fh.write(b"dash is stdout\n"))
    assert "dash is stdout" in capfd.readouterr().out
