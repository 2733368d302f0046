"""How good is the bundled demo model? One command, held-out scenes, the ordinary hf backend.

    .venv/bin/python -m bench.demo_quality [--frames 96] [--model demo] [--json out.json]

On held-out seeds (never trained on) it measures, through ``get_backend("hf", model)``:

- ``constrained`` agreement: per category, how often the model's command (decoding restricted to
  the 81 canonical answers) equals the scene's own command; next to it, in the same run, the
  majority baseline (always answering a category's most frequent option in these scenes) and the
  per-option recall, so a high figure cannot hide a model that never says the rare options;
- ``free`` mode: the share of greedy answers that pass ``parse_command`` first try, their
  agreement, and what regeneration adds (seeded sampling, up to 5 attempts, as the engine does);
- strategy validity (``parse_strategy``) first try and after regeneration, and how often the
  strategy names the scene's key facts (pedestrian, construction, red light, turn side);
- throughput (frames per second per mode) on this machine.
"""
from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import schemas
from annotate import parse
from annotate.backends import GenRequest, get_backend
from annotate.demo.run import agreement, ask_commands, heldout_scenes, parsed_choices
from prompts import load_prompt

MAX_ATTEMPTS = 5


def _regenerate(backend, scene_list, prompt: str, first: list[str], valid) -> tuple[list[str], int]:
    """Re-ask invalid answers with seeded sampling (seed = 1000*frame + attempt), up to MAX_ATTEMPTS."""
    answers, extra = list(first), 0
    for attempt in range(1, MAX_ATTEMPTS):
        todo = [i for i, a in enumerate(answers) if not valid(a)]
        if not todo:
            break
        reqs = [GenRequest(image=scene_list[i].image, prompt=prompt, seed=1000 * i + attempt) for i in todo]
        for i, a in zip(todo, backend.generate(reqs)):
            answers[i] = a
        extra += len(todo)
    return answers, extra


def _majority(scene_list) -> dict[str, float]:
    out = {}
    for cat in schemas.CATEGORIES:
        counts = collections.Counter(s.commands[cat] for s in scene_list)
        out[cat] = counts.most_common(1)[0][1] / len(scene_list)
    return out


def _recall(choices, scene_list) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for cat in schemas.CATEGORIES:
        out[cat] = {}
        for opt in schemas.OPTIONS[cat]:
            idx = [i for i, s in enumerate(scene_list) if s.commands[cat] == opt]
            hit = sum(1 for i in idx if choices[i] is not None and choices[i][cat] == opt)
            out[cat][opt] = f"{hit}/{len(idx)}"
    return out


def _mentions(text: str | None, scene) -> bool:
    """Whether a strategy names the scene's deciding facts (pedestrian, construction, red light, turn side)."""
    r = parse.parse_strategy(text)
    if not r.ok:
        return False
    t, a = r.text.lower(), scene.attributes
    need = []
    if a["pedestrian"]:
        need.append("pedestrian")
    if a["obstacle"]:
        need.append("construction")
    if a["light"] == "red":
        need.append("red")
    turn = a["curve"] or (a["route"] if a["route"] in ("left", "right") else None)
    if turn:
        need.append(turn)
    return all(w in t for w in need)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--model", default="demo")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    scene_list = heldout_scenes(args.frames)
    t_scenes = time.perf_counter() - t0
    backend = get_backend("hf", args.model, batch_size=args.batch_size)
    cmd_prompt, strat_prompt = load_prompt("paper_command").text, load_prompt("paper_strategy").text
    fig: dict = {"frames": args.frames, "model": args.model, "scene_seconds": round(t_scenes, 1)}

    t = time.perf_counter()
    constrained = parsed_choices(ask_commands(backend, scene_list, constrained=True))
    fig["constrained_fps"] = round(args.frames / (time.perf_counter() - t), 2)
    fig["constrained_valid"] = sum(c is not None for c in constrained) / args.frames
    fig["constrained_agreement"] = agreement(constrained, scene_list)
    fig["majority_baseline"] = _majority(scene_list)
    fig["constrained_recall"] = _recall(constrained, scene_list)

    t = time.perf_counter()
    free_raw = ask_commands(backend, scene_list, constrained=False)
    fig["free_fps"] = round(args.frames / (time.perf_counter() - t), 2)
    ok = lambda a: parse.parse_command(a).ok  # noqa: E731
    fig["free_valid_first_try"] = sum(map(ok, free_raw)) / args.frames
    fig["free_agreement_first_try"] = agreement(parsed_choices(free_raw), scene_list)
    regen, extra = _regenerate(backend, scene_list, cmd_prompt, free_raw, ok)
    fig["free_valid_after_regeneration"] = sum(map(ok, regen)) / args.frames
    fig["free_regenerations"] = extra
    fig["free_agreement_after_regeneration"] = agreement(parsed_choices(regen), scene_list)

    t = time.perf_counter()
    strat_raw = backend.generate([GenRequest(image=s.image, prompt=strat_prompt) for s in scene_list])
    fig["strategy_fps"] = round(args.frames / (time.perf_counter() - t), 2)
    sok = lambda a: parse.parse_strategy(a).ok  # noqa: E731
    fig["strategy_valid_first_try"] = sum(map(sok, strat_raw)) / args.frames
    sregen, sextra = _regenerate(backend, scene_list, strat_prompt, strat_raw, sok)
    fig["strategy_valid_after_regeneration"] = sum(map(sok, sregen)) / args.frames
    fig["strategy_regenerations"] = sextra
    fig["strategy_names_key_facts"] = sum(_mentions(a, s) for a, s in zip(sregen, scene_list)) / args.frames
    fig["strategy_exact_reference"] = sum(a.strip() == s.strategy for a, s in zip(sregen, scene_list)) / args.frames
    fig["example"] = {"seed": scene_list[0].seed, "commands": scene_list[0].commands, "strategy": sregen[0]}
    fig["total_seconds"] = round(time.perf_counter() - t0, 1)

    print(f"demo model quality on {args.frames} held-out scenes (hf backend, batch {args.batch_size})")
    print(f"{'category':<10} {'constrained':>11} {'majority':>9} {'free 1st':>9} {'free+regen':>11}   recall per option")
    for cat in schemas.CATEGORIES:
        rec = ", ".join(f"{o} {v}" for o, v in fig["constrained_recall"][cat].items())
        print(f"{cat:<10} {fig['constrained_agreement'][cat]:>11.1%} {fig['majority_baseline'][cat]:>9.1%} "
              f"{fig['free_agreement_first_try'][cat]:>9.1%} {fig['free_agreement_after_regeneration'][cat]:>11.1%}   {rec}")
    print(f"free-mode command valid first try {fig['free_valid_first_try']:.1%}, after regeneration "
          f"{fig['free_valid_after_regeneration']:.1%} ({extra} extra answers)")
    print(f"strategy valid first try {fig['strategy_valid_first_try']:.1%}, after regeneration "
          f"{fig['strategy_valid_after_regeneration']:.1%}; names the key facts {fig['strategy_names_key_facts']:.1%}")
    print(f"throughput (frames/s): constrained {fig['constrained_fps']}, free {fig['free_fps']}, strategy {fig['strategy_fps']}")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2) + "\n")
    return fig


if __name__ == "__main__":
    main()
