"""A store with planted defects for the quality tests (tests/annotate/test_quality_*.py).

A real nuScenes layout (:func:`annotate.demo.nuscenes_layout.write_nuscenes_layout`: one car
15 m ahead in every sample) of 3 scenes x 8 frames, annotated by hand: every frame says "a car
drives ahead ..., so keep the lane and maintain the current speed" with the commands that say the
same, except the planted ones (:data:`PLANTED`, by frame index in scene order). Embeddings are a
function of the text (identical texts, identical vectors), the near-duplicate's is its twin's
plus noise (cosine about 0.99).
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from PIL import Image

import prompts
from schemas import format_command, onehot, rows_to_table, set_identity

P = "When driving in the current scenario, the driving decision-making thinking process is: "
DIM = 16
ENCODER = "test/encoder"
CLEAN = {"direction": "CONTINUE_STRAIGHT", "lane": "KEEP_LANE", "speed": "MAINTAIN_SPEED", "emergency": "NO_ACTION"}
NUMBERS = ("one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen sixteen "
           "seventeen eighteen nineteen twenty twentyone twentytwo twentythree twentyfour").split()
TWIN = P + "a car drives ahead in the ego lane, so keep the lane and maintain the current speed."

#: frame index -> (strategy text, command changes, what it plants)
PLANTED: dict[int, tuple[str | None, dict[str, str], str]] = {
    0: (None, {}, "empty"),
    1: (P + "...", {}, "empty"),
    2: (P + "[your answer here]", {}, "placeholder"),
    3: (P + prompts.load_prompt("paper_strategy").text, {}, "prompt_copy"),
    4: (P + "keep the lane and maintain the current speed, " * 6, {}, "loop"),
    5: (TWIN, {}, "duplicate"),
    6: (TWIN, {}, "duplicate"),
    7: (TWIN.replace("current speed", "present speed"), {}, "near_duplicate"),
    8: (P + "a car drives ahead, so turn left at the intersection and maintain the current speed.", {},
        "contradiction direction"),
    9: (P + "a car drives ahead in the ego lane, so slow down and keep the lane.", {}, "contradiction speed"),
    10: (P + "a car drives ahead and there is no need to change lanes, so keep the lane at the current speed.", {},
         "negation (clean)"),
    11: (P + "a car drives ahead; prepare to turn left later but keep the lane and maintain the current speed.", {},
         "hedge (clean)"),
    13: (P + "a car drives ahead, so turn left here and maintain the current speed.", {"direction": "LEFT_TURN"},
         "flicker direction"),
    15: (P + "a bus is ahead in the ego lane, so keep the lane and maintain the current speed.", {}, "hallucination bus"),
    16: (P + "a pedestrian and a car are ahead, so keep the lane and maintain the current speed.", {},
         "hallucination pedestrian"),
}


def _embedding(text: str) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
    v = np.random.default_rng(seed).standard_normal(DIM).astype(np.float32)
    return v / np.linalg.norm(v)


def write_dataset(root: Path) -> list[dict]:
    """The nuScenes layout; returns its frames (key, meta) in scene order."""
    from annotate.demo.nuscenes_layout import write_nuscenes_layout
    from annotate.sources import open_source

    images = [[Image.new("RGB", (64, 36), (90 + 5 * i, 90, 90)) for i in range(8)] for _ in range(3)]
    write_nuscenes_layout(root, images, version="v1.0-mini", sweeps_per_interval=0, extra_channels=())
    return [{"key": f.key, "meta": f.meta, "image_path": f.image_path}
            for f in open_source("nuscenes", root, version="v1.0-mini").frames()]


def planted_rows(frames: list[dict]) -> list[dict]:
    """One row per frame: clean, or planted (:data:`PLANTED`)."""
    import json

    ident = set_identity(model_id="test/model", model_key="test/model", backend="hf", command_mode="free",
                         strategy_prompt_id="paper_strategy", strategy_prompt_sha256=prompts.load_prompt("paper_strategy").sha256,
                         command_prompt_id="paper_command", command_prompt_sha256="c" * 64, encoder_id=ENCODER)
    rows = []
    for i, f in enumerate(frames):
        text, changes, _ = PLANTED.get(i, (P + f"a car drives ahead in the ego lane at marker {NUMBERS[i]}, so keep the "
                                              "lane and maintain the current speed.", {}, "clean"))
        commands = {**CLEAN, **changes}
        valid = text is not None and i != 1
        emb = None
        if valid:
            emb = _embedding(text)
            if i == 7:
                emb = _embedding(TWIN) + np.random.default_rng(7).normal(0, 0.03, DIM).astype(np.float32)
                emb /= np.linalg.norm(emb)
        rows.append({"key": f["key"], "source": "nuscenes", "image_path": f["image_path"],
                     "meta": json.dumps(f["meta"]), **ident, "run_id": "planted",
                     "strategy_text": text, "strategy_valid": valid, "strategy_error": None if valid else "planted",
                     "strategy_embedding": emb, "strategy_raw": [text or ""], "strategy_attempts": 1,
                     "strategy_seeds": [None], "command_valid": True, "command_raw": [format_command(commands)],
                     "command_onehot": onehot(commands), "command_attempts": 1, "command_seeds": [None], **commands})
    return rows


def build(tmp: Path) -> tuple[Path, Path, list[str]]:
    """(dataset root, store, keys in scene order) of the planted store."""
    from store import StoreWriter

    root, store = tmp / "nuscenes", tmp / "store"
    frames = write_dataset(root)
    StoreWriter(store, embedding_dim=DIM, encoder_id=ENCODER, run_id="planted").write(
        rows_to_table(planted_rows(frames), DIM, ENCODER))
    return root, store, [f["key"] for f in frames]


def planted(kind: str, keys: list[str]) -> set[str]:
    """The keys planted with ``kind`` (e.g. "empty", "contradiction speed")."""
    return {keys[i] for i, (_, _, what) in PLANTED.items() if what == kind}
