"""``realad eval``: a store's commands against a reference (or another annotation set), per category.

The figures come from :mod:`annotate.evaluate`, the reference from :mod:`annotate.reference`
(a file ``realad reference --out`` wrote, or computed here from the dataset's recorded motion).
A check that refuses (no shared keys, unknown set or category, a reference for another dataset)
prints one ``error: ...`` line and exits 2.
"""
from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import typer

from annotate.cli.common import SPLIT_OPTION, VERSION_OPTION, UsageError, cli_errors, reference_table
from annotate.evaluate import compare_sets, evaluate
from annotate.evaluate_plots import write_plots
from annotate.quality import check_sections
from annotate.review import read_reviews, score_reviews
from store import open_store
from store.outputs import check_output, check_output_folder, write_output, write_output_text


def write_disagreements(table: pa.Table, path: str) -> None:
    """The disagreement list as .jsonl, .csv or .parquet (by the file's suffix), written atomically."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    suffix = disagreements_suffix(path)
    if suffix == ".parquet":
        write_output(path, lambda fh: pq.write_table(table, fh), "--disagreements")
    elif suffix == ".jsonl":
        write_output_text(path, "".join(json.dumps(r) + "\n" for r in table.to_pylist()), "--disagreements")
    else:
        write_output(path, lambda fh: pacsv.write_csv(table, fh), "--disagreements")


def disagreements_suffix(path: str) -> str:
    """The --disagreements file's format by its suffix, or one UsageError naming the ones there are."""
    suffix = Path(path).suffix.lower()
    if suffix not in (".parquet", ".jsonl", ".csv"):
        raise UsageError(f"--disagreements {path}: the file must end in .jsonl, .csv or .parquet")
    return suffix


def _human(store: str, files: list[str], skip_bad: bool, reference: tuple | None, as_json: bool) -> str:
    """``realad eval STORE --human FILE ...``: the figures of :mod:`annotate.review.score`."""
    with open_store(store, skip_bad=skip_bad) as st:
        for item in st.skipped:
            typer.echo(f"warning: skipped {item}", err=True)
        checked = read_reviews(files, st)
        table, name = None, None
        if reference:
            table, info = reference_table(*reference)
            name = f"the reference from {info.get('path') or info.get('root')}"
        report = score_reviews(st, checked, table, name)
    return json.dumps(report.to_dict()) if as_json else report.to_text()


def register(app: typer.Typer) -> None:
    """Add ``realad eval`` to the ``realad`` app."""

    @app.command("eval")
    def eval_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        reference: str | None = typer.Option(None, "--reference", help="Reference file (.jsonl or .parquet) "
                                                "that `realad reference --out` wrote."),
        reference_root: str | None = typer.Option(None, "--reference-root", help="Dataset root: compute the "
                                                     "reference from its recorded ego motion here."),
        source: str | None = typer.Option(None, "--source", "-s", help="With --reference-root: nuscenes | bench2drive."),
        version: str | None = VERSION_OPTION,
        split: str | None = SPLIT_OPTION,
        set_id: str | None = typer.Option(None, "--set", help="Only this annotation set: id, unique prefix "
                                           "(see `realad stats`) or a predicate picking one, e.g. \"command_mode = "
                                           "'constrained'\"; default: every set."),
        against_set: str | None = typer.Option(None, "--against-set", help="Compare --set with this set of the "
                                                  "same store instead of a reference (it gives the rows)."),
        category: list[str] | None = typer.Option(None, "--category", help="Only this category (repeatable): "
                                                     "direction, lane, speed, emergency."),
        as_json: bool = typer.Option(False, "--json", help="Print the figures as one JSON object."),
        plots: str | None = typer.Option(None, "--plots", help="Write PNG confusion matrices and a bar chart "
                                            "per set into this folder."),
        disagreements: str | None = typer.Option(None, "--disagreements", help="Write every disagreement "
                                                    "(set, key, category, annotation, reference) to this "
                                                    ".jsonl, .csv or .parquet file."),
        section: list[str] | None = typer.Option(None, "--section", help="Only this section (repeatable): "
                                                    "agreement, health, contradictions, flicker, grounding "
                                                    "(docs/quality.md); default: every one there is data for."),
        listed: list[str] | None = typer.Option(None, "--list", help="With --disagreements: what the file lists "
                                                   "(repeatable): disagreement (default), contradiction, flicker, "
                                                   "hallucination, health; then with kind and detail columns."),
        skip_bad: bool = typer.Option(False, "--skip-bad", help="Leave out unreadable shards (each is reported)."),
        human: list[str] | None = typer.Option(None, "--human", help="A review file that `realad report --review N`'s "
                                                "page downloaded (repeatable: several reviewers, or one reviewer's "
                                                "sessions): score what people judged instead, per set and field."),
    ) -> None:
        """Agreement, macro-F1, Cohen's kappa, majority baseline and confusion matrices per set and category,
        then the strategies' health, strategy-command contradictions, flicker and grounding (docs/quality.md).

        E.g. `realad eval STORE --reference-root /data/nuscenes --source nuscenes --version v1.0-trainval`,
        or `realad eval STORE --set A --against-set B` (model vs model, free vs constrained, a blind set
        against its seeing twin: with a reference too, how much of the agreement the image earns). With no
        reference option, the reference the store keeps (`realad store add-reference`); a store that keeps
        none gets the figures that need none (health, contradictions). With --human FILE:
        the share of each field reviewers judged right (95% Wilson interval), what they corrected, how often
        they sided with the annotation against the reference, and their agreement (Cohen's kappa).
        """
        with cli_errors():
            given = [name for name, v in (("--reference", reference), ("--reference-root", reference_root))
                     if v is not None]
            if len(given) > 1:
                raise UsageError("give one of --reference FILE, --reference-root ROOT --source S, or --set A "
                                 f"--against-set B (got {' and '.join(given)}); none: the store's own reference")
            if against_set is not None and set_id is None:
                raise UsageError("--against-set B needs --set A: the set whose annotations are compared with B's")
            if human:
                if against_set is not None or plots or disagreements or category or set_id is not None:
                    raise UsageError("--human FILE scores review files; it takes a --reference or --reference-root "
                                     "and --json, not --set / --against-set / --category / --plots / --disagreements")
                typer.echo(_human(store, human, skip_bad, given and (reference, reference_root, source, version, split),
                                  as_json))
                return
            if against_set is not None and section and set(section) != {"agreement"}:
                raise UsageError("--against-set B compares two sets' commands (the agreement); --section "
                                 f"{', '.join(x for x in section if x != 'agreement')} is per set: run `realad eval STORE "
                                 "--set A --section ...` for it")
            if listed and not disagreements:
                raise UsageError("--list names what --disagreements FILE lists; give --disagreements FILE")
            sections = check_sections(section)
            if disagreements:  # before the work: never inside a store, a known suffix
                disagreements_suffix(disagreements)
                check_output(disagreements, "--disagreements", [store])
            if plots:
                check_output_folder(plots, "--plots", [store])
            with open_store(store, skip_bad=skip_bad) as st:
                for item in st.skipped:
                    typer.echo(f"warning: skipped {item}", err=True)
                table, info = reference_table(reference, reference_root, source, version, split) if given else (None, None)
                if against_set is not None:  # the other set gives the rows; a reference only for the blind figures
                    report = compare_sets(st, set_id, against_set, categories=category, reference=table)
                else:  # none given: the reference the store keeps (realad store add-reference), if any
                    report = evaluate(st, table, set_id, categories=category, reference_info=info,
                                      sections=sections if section else None, version=version,
                                      frames=as_json or bool(listed))  # every flagged frame only where shown
            if plots:
                for path in write_plots(report, plots):
                    typer.echo(f"wrote {path}", err=True)
            if disagreements:
                kinds = [k for x in (listed or ["disagreement"]) for k in x.split(",") if k]
                write_disagreements(report.all_disagreements() if kinds == ["disagreement"] else report.listed(kinds),
                                    disagreements)
                typer.echo(f"wrote {disagreements}", err=True)
        typer.echo(json.dumps(report.to_dict()) if as_json else report.to_text())
