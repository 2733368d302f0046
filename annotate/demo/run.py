"""What ``realad demo`` runs (:mod:`annotate.cli.demo`): the whole pipeline on generated scenes with the
bundled demo model, offline.

It writes held-out synthetic scenes (:mod:`annotate.demo.scenes`, seeds never used in training) as a
nuScenes ``v1.0-mini`` layout, annotates them with ``--model demo`` through
:func:`annotate.engine.run_annotate` (nuscenes source, hf backend, default text encoder, store
writer: the code path of a real run), prints the run summary, a few stored rows and how they
compare with the scenes' own commands, and the next commands to try.

The helpers that ask the demo model about scenes and score its answers (:func:`ask_commands`,
:func:`agreement`) are shared by ``bench/demo_quality.py`` and ``tests/annotate/test_demo.py``.
"""
from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import schemas
from annotate import parse
from annotate.backends import GenRequest
from annotate.demo import motion, scenes
from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.demo.scenes import Scene
from annotate.engine import AnnotateConfig, run_annotate
from annotate.evaluate import evaluate
from annotate.reference import compute_reference
from annotate.report import write_report
from prompts import load_prompt
from schemas.errors import RealadError
from store import open_store

GROUND_TRUTH_FILE = "ground_truth.json"


def heldout_scenes(n: int, start: int | None = None) -> list[Scene]:
    """``n`` scenes with seeds ``start .. start+n-1`` (default: the held-out range), at 1600x900."""
    base = scenes.HELDOUT_SEED_BASE if start is None else start
    return [scenes.generate_scene(base + i) for i in range(n)]


def ask_commands(backend, scene_list: Sequence[Scene], *, constrained: bool, seed: int | None = None) -> list[str]:
    """The model's answers to the paper's command prompt, one per scene, in scene order."""
    prompt = load_prompt("paper_command").text
    reqs = [GenRequest(image=s.image, prompt=prompt, constrained=constrained, seed=seed) for s in scene_list]
    return backend.generate(reqs)


def parsed_choices(answers: Sequence[str]) -> list[dict | None]:
    """Each answer's command choices (``None`` where the answer is invalid)."""
    out = []
    for a in answers:
        r = parse.parse_command(a)
        out.append(r.choices if r.ok else None)
    return out


def agreement(choices: Sequence[dict | None], scene_list: Sequence[Scene]) -> dict[str, float]:
    """Per category, the fraction of scenes whose predicted option equals the scene's own command.

    An invalid answer (``None``) counts as a disagreement in every category.
    """
    if len(choices) != len(scene_list):
        raise DemoError(f"{len(choices)} answers for {len(scene_list)} scenes")
    n = max(1, len(scene_list))
    return {
        cat: sum(1 for c, s in zip(choices, scene_list) if c is not None and c[cat] == s.commands[cat]) / n
        for cat in schemas.CATEGORIES
    }


def write_demo_dataset(root: Path, frames: int) -> list[str]:
    """Write ``frames`` generated scenes as a nuScenes v1.0-mini layout at ``root`` plus its ground truth.

    Each scene becomes a nuScenes scene of its key frame and the 3 s after it (LIDAR_TOP-only
    lead-out samples), whose ego poses follow the scene's commands (:mod:`annotate.demo.motion`),
    so ``realad reference`` reads the scene's direction, speed and emergency back from the motion,
    and a ``sample_annotation`` (instance, category, visibility) for every object the scene drew that
    nuScenes has a category for (cars, pedestrians, cones, barriers), so grounding has real boxes.
    ``root/ground_truth.json`` maps each sample token to the scene's seed, commands, strategy and
    attributes, so the stored annotations can be compared with what the scenes show.
    """
    generated = [scenes.generate_scene(scenes.DEMO_SEED_BASE + i) for i in range(frames)]
    tokens = write_nuscenes_layout(root, [[s.image] for s in generated], version="v1.0-mini",
                                   motions=[motion.ego_motion(s.commands) for s in generated],
                                   lead_out_samples=motion.FUTURE_SAMPLES, objects=[[s.objects] for s in generated],
                                   focal_per_width=scenes.FOCAL_PER_WIDTH)
    truth = {
        tok: {"seed": s.seed, "commands": s.commands, "strategy": s.strategy, "attributes": s.attributes}
        for tok, s in zip(tokens, generated)
    }
    (root / GROUND_TRUTH_FILE).write_text(json.dumps(truth, indent=2) + "\n")
    return tokens


DEMO_MARKER = ".realad-demo"
#: Frames the demo's report puts in its review mode (``realad report --review``).
DEMO_REVIEW = 12
#: Said by every demo run: what the bundled model was and was not taught.
PROBS_NOTE = ("the demo model answers the paper's strategy prompt and its one-hot command prompt (free and constrained "
              "modes); it was never taught the probability prompt, so `--command-mode probs` with `--model demo` "
              "stores no valid command")


class DemoError(RealadError, ValueError):
    """The demo cannot run as asked (e.g. --out names a folder it did not make)."""


def run_demo(out: str | Path, frames: int = 24, *, progress: bool = True, echo=print) -> dict:
    """Build the dataset, annotate it into ``out/store``, print what happened; returns the figures."""
    if frames < 1:
        raise DemoError(f"--frames must be at least 1, got {frames}")
    out = Path(out).resolve()
    root, store_dir = out / "nuscenes", out / "store"
    marker = out / DEMO_MARKER
    if out.exists() and not out.is_dir():
        raise DemoError(f"--out {out} is a file; give a folder (new, empty, or one `realad demo` made)")
    existing = next((p for p in [out, *out.parents] if p.exists()), None)
    if existing is not None and not (existing.is_dir() and os.access(existing, os.W_OK | os.X_OK)):
        what = "a file" if not existing.is_dir() else "not writable"
        raise DemoError(f"--out {out}: {existing} is {what}; give a folder the demo can write")
    if out.exists() and any(out.iterdir()) and not marker.exists():
        # only a folder this command made is ever cleared: `--out .` in a repo must not delete anything
        raise DemoError(f"{out} exists and was not made by `realad demo`; give an empty or new folder to --out")
    for p in (root, store_dir):  # a demo folder is regenerated as a whole, never mixed with an old one
        if p.exists():
            shutil.rmtree(p)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("made by `realad demo`; the command may clear nuscenes/ and store/ here when run again\n")
    echo(f"writing {frames} generated front-camera frames as a nuScenes v1.0-mini layout in {root}, each with the "
         f"3 s of ego motion its commands imply (LIDAR_TOP-only lead-out samples, which `realad frames` reports "
         f"as samples without a CAM_FRONT key frame)")
    write_demo_dataset(root, frames)
    truth = json.loads((root / GROUND_TRUTH_FILE).read_text())
    echo("annotating them with the bundled demo model (hf backend, paper prompts, default text encoder)")
    echo(f"  ({PROBS_NOTE})")
    cfg = AnnotateConfig(
        root=str(root),
        store=str(store_dir),
        model="demo",
        source="nuscenes",
        source_options={"version": "v1.0-mini"},
        progress=progress,
    )
    summary = run_annotate(cfg)
    echo(summary.to_text())
    st = open_store(store_dir)
    try:
        rows = st.sql(
            "SELECT key, direction, lane, speed, emergency, strategy_text FROM annotations ORDER BY key"
        ).to_pylist()
    finally:
        st.close()
    agree = {cat: 0 for cat in schemas.CATEGORIES}
    for r in rows:
        for cat in schemas.CATEGORIES:
            agree[cat] += int(r[cat] == truth[r["key"]]["commands"][cat])
    echo("\nA few stored rows (model answer | the scene's own command):")
    for r in rows[:4]:
        gt = truth[r["key"]]["commands"]
        echo(f"  {r['key']}")
        for cat in schemas.CATEGORIES:
            echo(f"    {cat:<9} {str(r[cat]):<18} | {gt[cat]}")
        echo(f"    strategy: {r['strategy_text']}")
    n = max(1, len(rows))
    echo("\nAgreement with the scenes' own commands: "
         + ", ".join(f"{cat} {agree[cat]}/{len(rows)}" for cat in schemas.CATEGORIES))

    eval_cmd = f"realad eval {store_dir} --reference-root {root} --source nuscenes --version v1.0-mini"
    reference = compute_reference(root, "nuscenes", version="v1.0-mini")
    quality = evaluate(store_dir, reference, reference_info={"root": str(root)})
    echo(f"\nAgainst the commands the scenes' recorded ego motion implies (`{eval_cmd}`):")
    echo(quality.to_text(confusion=False))

    with open_store(store_dir) as st:  # the same page as `realad report STORE --reference-root ROOT ...`
        page = write_report(st, out / "report.html", reference=reference,
                            reference_info={"root": str(root), "source": "nuscenes", "version": "v1.0-mini"},
                            review=min(DEMO_REVIEW, len(rows)))
    echo(f"\nA page to look at (figures, charts, failures, a gallery against the reference): {page.path}")
    echo(f"  with a review mode (press r in it) of {page.review} frames to judge by keyboard; its download is scored by "
         f"`realad eval {store_dir} --human FILE` and kept by `realad store add-reviews {store_dir} FILE`")
    key = rows[0]["key"] if rows else "KEY"
    echo("\nNext, try:")
    echo(f'  realad query {store_dir} "SELECT speed, emergency, count(*) AS n FROM annotations GROUP BY ALL ORDER BY n DESC"')
    echo(f"  realad show {store_dir} {key}")
    echo(f"  realad stats {store_dir}")
    echo(f"  {eval_cmd} --plots {out / 'plots'}")
    echo(f"  ground truth per sample token: {root / GROUND_TRUTH_FILE}")
    return {
        "summary": summary,
        "rows": len(rows),
        "agreement": {cat: agree[cat] / n for cat in schemas.CATEGORIES},
        "quality": quality.to_dict(),  # realad eval's figures against the recorded motion
        "report": str(page.path),
        "review": page.review,  # frames in the page's review mode
        "store": str(store_dir),
        "root": str(root),
    }
