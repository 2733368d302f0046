"""A store to review, review files written by hand, and a reviewer at the page (shared by the review tests).

The files are built here from the format's description (``annotate.review.fileformat``), not by the
code under test, so a test that reads one checks the reader against the documented format.
"""
from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

from browser_fixtures import Opened
from store_rows import ENCODER, expected_choices, make_rows, set_fields

from schemas import CATEGORIES, OPTIONS, rows_to_table
from store import StoreWriter
from store.reviews import store_identity

DIM = 8
KEYS = [f"frame-{i:03d}" for i in range(40)]
KEYS_B = KEYS[:24]
SID_A = set_fields(model_id="test/model-a")["annotation_set"]
SID_B = set_fields(model_id="test/model-b")["annotation_set"]
T0 = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)
#: keys whose reference direction differs from set A's answer (the "disagrees" stratum of set A)
FLIPPED = set(KEYS[30:36])


def build_store(root: Path, images: Path | None = None) -> Path:
    """Set A over 40 frames, set B over 24 (other answers); with ``images``, a real JPEG per key."""
    from PIL import Image

    if images is not None:
        images.mkdir(parents=True, exist_ok=True)
        for i, k in enumerate(KEYS):
            img = Image.new("RGB", (640, 360), ((37 * i) % 256, (91 * i) % 256, (53 * i) % 256))
            img.paste((255, 255, 255), (40 + 10 * i % 500, 200, 120 + 10 * i % 500, 300))
            img.save(images / f"{k}.jpg", "JPEG", quality=85)
    for keys, salt, model in ((KEYS, "", "test/model-a"), (KEYS_B, "b", "test/model-b")):
        run = f"run-{model[-1]}"
        rows = make_rows(keys, DIM, salt=salt, model_id=model, run_id=run, created_at=T0)
        if images is not None:
            for r in rows:
                r["image_path"] = str(images / f"{r['key']}.jpg")
        StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id=run).write(rows_to_table(rows, DIM, ENCODER))
    return root


def answer(key: str, field: str, salt: str = "") -> str:
    """What :func:`build_store` stored for ``key``'s ``field`` (set A: salt "", set B: "b")."""
    if field == "strategy":
        return f"Drive carefully near {key}{salt}."
    return expected_choices(key, salt)[field]


def other(field: str, option: str) -> str:
    return next(o for o in OPTIONS[field] if o != option)


def reference_rows() -> list[dict[str, Any]]:
    """A nuScenes-like reference over KEYS: set A's answers, direction flipped on FLIPPED, no lane."""
    rows = []
    for k in KEYS:
        c = dict(expected_choices(k))
        if k in FLIPPED:
            c["direction"] = other("direction", c["direction"])
        rows.append({"key": k, "dataset": "nuscenes", **{cat: c[cat] for cat in CATEGORIES if cat != "lane"},
                     "lane": None})
    return rows


def verdict(key: str, field: str, verdict: str, *, sid: str = SID_A, corrected: str | None = None, note: str = "",
            time: str = "2026-12-18T10:00:00.000Z", salt: str = "") -> dict[str, Any]:
    return {"key": key, "annotation_set": sid, "field": field, "verdict": verdict, "corrected": corrected,
            "note": note, "time": time, "annotation": answer(key, field, salt)}


def review_doc(store: Path, reviewer: str, verdicts: list[dict[str, Any]]) -> dict[str, Any]:
    ident = store_identity(store)
    return {"format": "realad-reviews", "version": 1, "reviewer": reviewer, "saved_at": "2026-12-18T10:05:00.000Z",
            "page": {"id": "p" * 16, "seed": 0, "sample": len(verdicts)},
            "store": {**ident, "path": str(store)}, "verdicts": verdicts}


def write_review(path: Path, store: Path, reviewer: str, verdicts: list[dict[str, Any]]) -> Path:
    path.write_text(json.dumps(review_doc(store, reviewer, verdicts), indent=1))
    return path


class Reviewer:
    """A page in its own browser context (its own local storage), driven by the keyboard only."""

    def __init__(self, browser, path: Path) -> None:
        self.context = browser.new_context(accept_downloads=True, viewport={"width": 1400, "height": 1000})
        self.path = path
        self.opened = Opened(self.context, path)
        self.page = self.opened.page
        self.page.wait_for_selector("#review[data-review-ready='1']")

    def keys(self, *keys: str) -> None:
        for k in keys:
            self.page.keyboard.press(k)

    def data(self) -> dict:
        return json.loads(self.page.text_content("#realad-review-data"))

    def verdicts_shown(self) -> dict[tuple[int, str], str]:
        got = self.page.eval_on_selector_all(
            ".rcard .rfield[data-verdict]:not([data-verdict=''])",
            "els => els.map(e => [e.closest('.rcard').dataset.i, e.dataset.field, e.dataset.verdict])")
        return {(int(i), f): v for i, f, v in got}

    def reopen(self) -> None:
        """Close the tab and open the page again in the same browser profile."""
        self.opened.close()
        self.opened = Opened(self.context, self.path)
        self.page = self.opened.page
        self.page.wait_for_selector("#review[data-review-ready='1']")

    def download(self, out: Path) -> Path:
        with self.page.expect_download() as dl:
            self.keys("d")
        assert dl.value.suggested_filename.startswith("reviews-") and dl.value.suggested_filename.endswith(".json")
        dl.value.save_as(out)
        return out

    def close(self) -> None:
        self.context.close()
