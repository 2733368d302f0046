"""The blind baseline: how much of a set's agreement does the image earn?

``realad annotate --image-policy blank`` asks the same model the same prompts with a mid-grey image
of the frame's size instead of the frame (:func:`annotate.images.blank_like`), as its own annotation set. A model
that reads the scene loses agreement when blinded; what it keeps is what the prompt and the
dataset's priors give away (DriveBench, 2025: driving VLMs answer plausibly with no image, with a
go-straight bias).

Per category, on the frames both sets answered validly (and the reference states, with one):

- ``agreement`` / ``blind_agreement``: each set's agreement with the reference;
- ``image_gain``: ``agreement - blind_agreement`` (percentage points the image adds);
- ``image_share``: ``image_gain / agreement``: the part of the agreement the image is responsible
  for (1: all of it; 0 or below: the image adds nothing);
- ``same_answer``: the share of frames where the blind set gives the seeing set's option (with no
  reference this is the one figure: how often the image changes the answer at all).
"""
from __future__ import annotations

from typing import Any

from annotate.quality.rows import QualityRows
from schemas import CATEGORIES


def blind_comparison(rows: QualityRows, seeing: str, blind: str, *, reference: bool) -> dict[str, Any]:
    """Per category the figures of the module docstring, from the rows table (both sets in it);
    ``reference``: the table has ``ref_<category>`` columns."""
    st, rows_table = rows.st, rows.table
    out: dict[str, Any] = {"set": seeing, "blind_set": blind, "categories": {}}
    for cat in CATEGORIES:
        ref = f" AND a.ref_{cat} IS NOT NULL" if reference else ""
        agree = (f"count(*) FILTER (WHERE a.{cat} = a.ref_{cat}) AS right_a, "
                 f"count(*) FILTER (WHERE b.{cat} = a.ref_{cat}) AS right_b, ") if reference else ""
        t = st.sql(f"SELECT count(*) AS n, {agree}count(*) FILTER (WHERE a.{cat} = b.{cat}) AS same "
                   f"FROM {rows_table} AS a JOIN {rows_table} AS b ON a.key = b.key "
                   f"WHERE a.annotation_set = $a AND b.annotation_set = $b AND a.{cat} IS NOT NULL "
                   f"AND b.{cat} IS NOT NULL{ref}", {"a": seeing, "b": blind}).to_pylist()[0]
        n = int(t["n"])
        fig: dict[str, Any] = {"frames": n, "same_answer": t["same"] / n if n else None}
        if reference:
            a = t["right_a"] / n if n else None
            b = t["right_b"] / n if n else None
            fig.update(agreement=a, blind_agreement=b, image_gain=None if a is None else a - b,
                       image_share=(a - b) / a if a else None)
        out["categories"][cat] = fig
    return out


__all__ = ["blind_comparison"]
