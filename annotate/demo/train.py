"""Train the bundled demo model: a tiny Qwen2-VL that reads synthetic scenes (``annotate.demo.scenes``).

One run builds (or, with ``--continue-from``, continues) the model, deterministically from
``--seed``. The shipped ``annotate/demo/model/`` took three runs, about 40 minutes in all on a
shared 2-core CPU; their exact commands are in its ``TRAINING.md`` (one run with the defaults is
only the first stage). Each run:

1. a corpus of the paper's prompts, the 81 canonical command answers and reference strategies of
   generated scenes trains the byte-level BPE tokenizer; :func:`annotate.demo.tiny.build_tiny_vlm`
   builds a random-weight Qwen2-VL (a real transformers architecture) with that tokenizer and a
   processor whose pixel budget turns a 1600x900 frame into 224x112 pixels (32 image tokens);
2. ``--scenes`` training scenes (seeds from :data:`annotate.demo.scenes.TRAIN_SEED_BASE`; held-out evaluation
   seeds start at :data:`annotate.demo.scenes.HELDOUT_SEED_BASE`) are rendered (at 800x450 by default: 16:9 like the
   1600x900 camera, which the processor brings to the same 224x112 input) and pre-processed once
   by the processor itself;
3. each step trains on a batch of (scene, prompt) pairs built exactly as the ``hf`` backend
   builds its inputs — ``processor.apply_chat_template`` of one user turn (image, then the
   paper's strategy or command prompt) with the generation prompt, left padding — followed by the
   reference answer and ``<|im_end|>``; the loss covers the answer tokens only;
4. AdamW with warm-up and cosine decay; the model is saved with ``save_pretrained`` (weights in
   float16, loaded as float32 on CPU) together with the processor, and ``TRAINING.md`` records
   the command, seed, steps, minutes and losses.

The model then runs through the ordinary ``hf`` backend as ``--model demo``.
"""
from __future__ import annotations

import argparse
import json
import math
import random
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from annotate.backends import get_backend
from annotate.demo import scenes, tiny
from annotate.demo.run import agreement, ask_commands, heldout_scenes, parsed_choices
from prompts import load_prompt

#: Where the package looks for the demo model (``--model demo``).
DEMO_DIR = Path(__file__).resolve().parent / "model"
#: Pixel budget: a 1600x900 frame becomes 224x112 (16x8 patches of 14, 32 tokens after 2x2 merge).
MAX_PIXELS = 32_000
#: The prompts the model answers, and how often each is drawn for a training batch.
PROMPT_WEIGHTS = {"paper_strategy": 0.4, "paper_command": 0.6}


@dataclass(frozen=True)
class ModelSize:
    """The architecture sizes handed to :func:`annotate.demo.tiny.build_tiny_vlm`."""

    vocab_size: int = 1024
    hidden_size: int = 96
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 256
    vision_depth: int = 2
    vision_embed: int = 64
    vision_heads: int = 2


def answer_text(scene: scenes.Scene, prompt_id: str) -> str:
    """The reference answer of a scene to one of the paper's prompts."""
    if prompt_id == "paper_strategy":
        return scene.strategy
    if prompt_id == "paper_command":
        return scene.command_text
    raise ValueError(f"the demo model is not trained on prompt {prompt_id!r}")


def tokenizer_corpus(n: int) -> list[str]:
    """Prompts, canonical answers and the strategies of ``n`` training scenes (attributes only, no pixels)."""
    texts = tiny.default_corpus()
    for i in range(n):
        seed = scenes.TRAIN_SEED_BASE + i
        attrs = scenes.sample_attributes(random.Random(seed))
        texts.append(scenes.strategy_text(attrs, scenes.decide(attrs), random.Random(f"strategy-{seed}")))
    return texts


def phrase_tokenizer(tokenizer, corpus: list[str], vocab_size: int = 8000, min_frequency: int = 30):
    """Retrain ``tokenizer`` (from :func:`annotate.demo.tiny.build_tokenizer`) with phrase-level merges.

    The byte-level BPE keeps its special tokens, padding side and chat template, but its
    pre-tokenizer splits only after line ends and ``"; "``, so BPE may merge across words: each
    line of the fixed prompts becomes one or a few tokens (the command prompt is about 30 tokens
    instead of about 380) and frequent strategy clauses become single tokens. Sequences shrink
    about 4x, which is what makes training on two CPU cores take minutes. The prompts are
    repeated in the corpus so their lines pass ``min_frequency``.
    """
    from tokenizers import Regex, pre_tokenizers

    tokenizer.backend_tokenizer.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(r"\n|; "), behavior="merged_with_previous"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    prompts = [load_prompt(pid).text for pid in sorted(set(PROMPT_WEIGHTS) | {"paper_command_probs"})]
    return tokenizer.train_new_from_iterator(
        corpus + prompts * (2 * min_frequency), vocab_size=vocab_size, min_frequency=min_frequency
    )


def chat_prefix_ids(processor, prompt_text: str, image_tokens: int) -> list[int]:
    """Token ids of the chat-templated user turn (image + prompt) + generation prompt, as the hf backend builds it."""
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt_text}]}]
    text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
    text = text.replace("<|image_pad|>", "<|image_pad|>" * image_tokens, 1)
    return processor.tokenizer(text, add_special_tokens=False)["input_ids"]


def build_examples(processor, n_scenes: int, render_size: tuple[int, int], log) -> tuple[torch.Tensor, torch.Tensor, dict, list[dict]]:
    """Render and pre-process the training scenes; returns pixels, grid, prompt prefixes, answers.

    Scenes render at ``render_size`` (16:9; the processor brings any such size to the same
    224x112 input, and the held-out evaluation uses full 1600x900 frames).
    """
    prompt_ids = list(PROMPT_WEIGHTS)
    pixels, grid = [], None
    answers: list[dict] = []
    t0 = time.time()
    for i in range(n_scenes):
        scene = scenes.generate_scene(scenes.TRAIN_SEED_BASE + i, size=render_size)
        enc = processor.image_processor(images=[scene.image], return_tensors="pt")
        if grid is None:
            grid = enc["image_grid_thw"]
        elif not torch.equal(grid, enc["image_grid_thw"]):
            raise RuntimeError(f"scene {i}: image grid {enc['image_grid_thw'].tolist()} differs from {grid.tolist()}")
        pixels.append(enc["pixel_values"].to(torch.float16))
        answers.append(
            {
                pid: processor.tokenizer(answer_text(scene, pid) + "<|im_end|>", add_special_tokens=False)["input_ids"]
                for pid in prompt_ids
            }
        )
        if (i + 1) % 500 == 0:
            log(f"  rendered {i + 1}/{n_scenes} scenes ({time.time() - t0:.0f} s)")
    merge = processor.image_processor.merge_size
    image_tokens = int(grid.prod()) // (merge * merge)
    prefixes = {pid: chat_prefix_ids(processor, load_prompt(pid).text, image_tokens) for pid in prompt_ids}
    return torch.stack(pixels), grid, prefixes, answers


def check_prefix(processor, prefixes: dict, answers: list[dict]) -> None:
    """Fail early unless the trained-on ids are what the hf backend feeds the model.

    The prefix must equal the processor's own ``input_ids`` for the chat text and an image, and
    prefix + answer must tokenize jointly as their concatenation.
    """
    image = scenes.generate_scene(scenes.TRAIN_SEED_BASE).image
    for pid, prefix in prefixes.items():
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": load_prompt(pid).text}]}]
        text = processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
        ref = processor(text=[text], images=[image], return_tensors="pt")["input_ids"][0].tolist()
        if ref != prefix:
            raise RuntimeError(f"{pid}: the training prefix differs from the processor's input_ids")
        joint_text = processor.tokenizer.decode(prefix + answers[0][pid], skip_special_tokens=False)
        joint = processor.tokenizer(joint_text, add_special_tokens=False)["input_ids"]
        if joint != prefix + answers[0][pid]:
            raise RuntimeError(f"{pid}: the answer does not tokenize as a continuation of the prompt")


def make_batch(items: list[tuple[int, str]], pixels, grid, prefixes, answers, pad_id: int, image_token_id: int) -> dict:
    """Left-padded inputs, attention mask, answer-only labels and the scenes' pixels for one batch."""
    seqs, labels = [], []
    for idx, pid in items:
        prefix, ans = prefixes[pid], answers[idx][pid]
        seqs.append(prefix + ans)
        labels.append([-100] * len(prefix) + ans)
    width = max(len(s) for s in seqs)
    input_ids = torch.full((len(seqs), width), pad_id, dtype=torch.long)
    lab = torch.full((len(seqs), width), -100, dtype=torch.long)
    mask = torch.zeros((len(seqs), width), dtype=torch.long)
    for row, (s, targets) in enumerate(zip(seqs, labels)):
        input_ids[row, width - len(s) :] = torch.tensor(s)
        lab[row, width - len(s) :] = torch.tensor(targets)
        mask[row, width - len(s) :] = 1
    pv = torch.cat([pixels[idx] for idx, _ in items]).to(torch.float32)
    return {
        "input_ids": input_ids,
        "attention_mask": mask,
        "mm_token_type_ids": (input_ids == image_token_id).long(),
        "labels": lab,
        "pixel_values": pv,
        "image_grid_thw": grid.repeat(len(items), 1),
    }


def answer_loss(model, batch: dict) -> torch.Tensor:
    """Cross-entropy over the answer tokens only.

    With left padding the answers sit at the end of every row, so only the last
    ``longest answer + 1`` positions need logits (``logits_to_keep``): the language-model head
    never runs over the long prompts.
    """
    labels = batch["labels"]
    keep = int((labels != -100).sum(dim=1).max()) + 1
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    logits = model(**inputs, logits_to_keep=keep).logits  # positions W-keep .. W-1
    target = labels[:, -keep + 1 :]
    return torch.nn.functional.cross_entropy(
        logits[:, :-1].reshape(-1, logits.shape[-1]).float(), target.reshape(-1), ignore_index=-100
    )


def _fresh_model(work: Path, seed: int, corpus_scenes: int, size: ModelSize, log):
    """A random-weight model with the phrase tokenizer, saved in ``work`` and loaded back from it."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    log(f"building tokenizer + random-weight model in {work}")
    corpus = tokenizer_corpus(corpus_scenes)
    tiny.build_tiny_vlm(
        work, arch="qwen2_vl", corpus=corpus, min_pixels=28 * 28, max_pixels=MAX_PIXELS, seed=seed, **vars(size)
    )
    processor = AutoProcessor.from_pretrained(work, local_files_only=True)
    model = AutoModelForImageTextToText.from_pretrained(work, dtype=torch.float32, local_files_only=True)
    tokenizer = phrase_tokenizer(processor.tokenizer, corpus)
    for tok in tiny.SPECIAL_TOKENS:  # the model config refers to these ids
        if tokenizer.convert_tokens_to_ids(tok) != processor.tokenizer.convert_tokens_to_ids(tok):
            raise RuntimeError(f"retrained tokenizer moved special token {tok}")
    torch.manual_seed(seed)
    model.resize_token_embeddings(len(tokenizer), mean_resizing=False)
    processor = type(processor)(
        image_processor=processor.image_processor,
        tokenizer=tokenizer,
        video_processor=processor.video_processor,
        chat_template=processor.chat_template,
    )
    processor.save_pretrained(work)
    model.save_pretrained(work)
    processor = AutoProcessor.from_pretrained(work, local_files_only=True)  # train on what loads back
    model = AutoModelForImageTextToText.from_pretrained(work, dtype=torch.float32, local_files_only=True)
    log(f"tokenizer: {len(tokenizer)} tokens")
    return processor, model


def train(args: argparse.Namespace) -> dict:
    """Build, train and save the demo model; returns the figures written to TRAINING.md."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    log = print
    t_start = time.time()
    size = ModelSize()
    work = Path(tempfile.mkdtemp(prefix="realad-demo-train-"))
    prior_stages: list[dict] = []
    if args.continue_from:
        log(f"continuing from {args.continue_from}")
        prior_stages = json.loads((Path(args.continue_from) / "training.json").read_text())["stages"]
        processor = AutoProcessor.from_pretrained(args.continue_from, local_files_only=True)
        model = AutoModelForImageTextToText.from_pretrained(args.continue_from, dtype=torch.float32, local_files_only=True)
    else:
        processor, model = _fresh_model(work, args.seed, args.corpus_scenes, size, log)
    log(f"rendering {args.scenes} training scenes")
    t_data = time.time()
    pixels, grid, prefixes, answers = build_examples(processor, args.scenes, tuple(args.render_size), log)
    check_prefix(processor, prefixes, answers)
    data_s = time.time() - t_data
    log(f"  data ready in {data_s:.0f} s; prompt tokens: " + ", ".join(f"{k}={len(v)}" for k, v in prefixes.items()))
    n_params = sum(p.numel() for p in model.parameters())
    log(f"model: {n_params} parameters")

    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, betas=(0.9, 0.98), weight_decay=0.01)
    warmup = max(1, args.steps // 20)

    def lr_at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        t = (step - warmup) / max(1, args.steps - warmup)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    rng = random.Random(args.seed)
    pad_id = processor.tokenizer.pad_token_id
    image_token_id = model.config.image_token_id
    pids, weights = list(PROMPT_WEIGHTS), list(PROMPT_WEIGHTS.values())
    history = []
    t_train = time.time()
    for step in range(args.steps):
        items = [(rng.randrange(args.scenes), rng.choices(pids, weights)[0]) for _ in range(args.batch_size)]
        batch = make_batch(items, pixels, grid, prefixes, answers, pad_id, image_token_id)
        loss = answer_loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        if (step + 1) % args.log_every == 0 or step + 1 == args.steps:
            recent = float(np.mean(history[-args.log_every :]))
            log(f"step {step + 1}/{args.steps} loss {recent:.4f} lr {sched.get_last_lr()[0]:.2e} "
                f"({(time.time() - t_train) / 60:.1f} min)")
    train_min = (time.time() - t_train) / 60
    model.eval()
    final = _per_prompt_loss(model, pixels, grid, prefixes, answers, pad_id, image_token_id)

    out_dir = Path(args.out)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    model.to(torch.float16).save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    shutil.rmtree(work, ignore_errors=True)
    command = (f"python -m annotate.demo.train --seed {args.seed} --scenes {args.scenes} --steps {args.steps} "
               f"--batch-size {args.batch_size} --lr {args.lr} --render-size {args.render_size[0]} {args.render_size[1]}"
               + (f" --continue-from {args.continue_from}" if args.continue_from else "") + f" --out {args.out}")
    stages = prior_stages + [{
        "command": command,
        "minutes": round((time.time() - t_start) / 60, 2),
        "final_train_loss_last_100": round(float(np.mean(history[-100:])), 4),
    }]
    figures = {
        "stages": stages,
        "seed": args.seed,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "scenes": args.scenes,
        "parameters": n_params,
        "sizes": vars(size),
        "max_pixels": MAX_PIXELS,
        "data_minutes": round(data_s / 60, 2),
        "train_minutes": round(train_min, 2),
        "total_minutes": round((time.time() - t_start) / 60, 2),
        "threads": args.threads,
        "render_size": list(args.render_size),
        "final_train_loss_last_100": round(float(np.mean(history[-100:])), 4),
        "final_loss_per_prompt": final,
        "torch": torch.__version__,
    }
    log("measuring held-out agreement through the hf backend")
    figures["heldout"] = heldout_quality(out_dir, args.eval_frames)
    (out_dir / "training.json").write_text(json.dumps(figures, indent=2) + "\n")
    (out_dir / "TRAINING.md").write_text(training_md(figures))
    log(json.dumps(figures, indent=2))
    return figures


def heldout_quality(model_dir: Path, frames: int) -> dict:
    """Constrained-mode agreement per category on held-out scenes, through the ordinary hf backend."""
    scene_list = heldout_scenes(frames)
    backend = get_backend("hf", str(model_dir), batch_size=8)
    choices = parsed_choices(ask_commands(backend, scene_list, constrained=True))
    return {"frames": frames, "constrained_agreement": {k: round(v, 4) for k, v in agreement(choices, scene_list).items()}}


def training_md(fig: dict) -> str:
    """The model card of the demo model (from its ``training.json``): how it was made, how well it does."""
    agree = fig["heldout"]["constrained_agreement"]
    cmd = "\n    ".join(st["command"] for st in fig["stages"])
    stage_rows = "\n".join(
        f"| {i + 1} | `{st['command']}` | {st['minutes']} | {st['final_train_loss_last_100']} |"
        for i, st in enumerate(fig["stages"])
    )
    total = round(sum(st["minutes"] for st in fig["stages"]), 1)
    return f"""# The bundled demo model

A tiny **Qwen2-VL** (`Qwen2VLForConditionalGeneration`, {fig['parameters']:,} parameters, weights stored in
float16, loaded as float32 on CPU) trained on synthetic front-camera scenes from `annotate/demo/scenes.py`
to answer the paper's strategy prompt (`paper_strategy`) and one-hot command prompt
(`paper_command`). It exists so that `realad demo`, the tests and newcomers without a GPU can run
the whole pipeline with answers that make sense. It knows nothing about real roads: use a real VLM
(`--model /path/to/Qwen2.5-VL-7B-Instruct`, ...) for real data.

## Retrain

    {cmd}

({'stages run one after the other, each continuing from the folder the previous one wrote; the last one ' if len(fig['stages']) > 1 else ''}writes the model folder: weights, config, processor, tokenizer, chat template, `training.json`, this file).

| stage | command | minutes (rendering + training) | final loss (last 100 steps) |
|---|---|---|---|
{stage_rows}

Total: {total} minutes on a 2-core CPU shared with other jobs (so timings vary by 2-3x).

| | |
|---|---|
| seed | {fig['seed']} |
| last stage: training scenes | {fig['scenes']} (seeds {scenes.TRAIN_SEED_BASE}..{scenes.TRAIN_SEED_BASE + fig['scenes'] - 1}), rendered at {fig['render_size'][0]}x{fig['render_size'][1]} |
| last stage: steps x batch | {fig['steps']} x {fig['batch_size']} (prompt mix {PROMPT_WEIGHTS}) |
| optimiser | AdamW, lr {fig['lr']}, warm-up 5 %, cosine to 5 %, clip 1.0 |
| last stage: minutes | {fig['data_minutes']} rendering + {fig['train_minutes']} training ({fig['threads']} threads) |
| final loss | {fig['final_train_loss_last_100']} (mean of the last 100 steps); per prompt after training: {fig['final_loss_per_prompt']} |
| sizes | {fig['sizes']} |
| input | 1600x900 frames -> 224x112 pixels (`max_pixels` {fig['max_pixels']}), 32 image tokens |
| torch | {fig['torch']} |

Tokenizer: byte-level BPE retrained on the prompts, the 81 canonical answers and generated strategies,
with a pre-tokenizer that splits only after line ends and `"; "`, so the fixed prompt lines and
frequent strategy clauses become single tokens (the command prompt is about 30 tokens instead of
about 380). That keeps sequences short enough to train on two CPU cores.

## Quality on held-out scenes

Constrained mode (decoding restricted to the 81 canonical answers), {fig['heldout']['frames']} held-out
scenes (seeds from {scenes.HELDOUT_SEED_BASE}), through the ordinary `hf` backend, batch size 8:

| direction | lane | speed | emergency |
|---|---|---|---|
| {agree['direction']:.1%} | {agree['lane']:.1%} | {agree['speed']:.1%} | {agree['emergency']:.1%} |

Free mode, regeneration, strategy validity, per-option recall and a majority baseline:
`python -m bench.demo_quality` (its figures for the shipped model are appended below when measured).

## What the scenes teach

The rules are in `annotate/demo/scenes.py` (`decide`): a pedestrian in the ego lane -> EMERGENCY_BRAKE +
DECELERATE; a red light -> DECELERATE + PARK (the one-hot vocabulary has no STOP; PARK is its only
"complete stop"); a construction site in the ego lane -> CHANGE_LANE_LEFT/RIGHT toward the free lane
the chevron board points to; a near lead vehicle -> DECELERATE; a far one or a green light ->
MAINTAIN_SPEED; a clear road -> ACCELERATE; a curve or a turn arrow at an intersection ->
LEFT_TURN / RIGHT_TURN (+ DECELERATE).
"""


@torch.no_grad()
def _per_prompt_loss(model, pixels, grid, prefixes, answers, pad_id: int, image_token_id: int) -> dict[str, float]:
    """Mean answer-token loss per prompt over the first 64 training scenes, after training."""
    out = {}
    n = min(64, len(answers))
    for pid in prefixes:
        vals = []
        for start in range(0, n, 16):
            items = [(i, pid) for i in range(start, min(n, start + 16))]
            vals.append(float(answer_loss(model, make_batch(items, pixels, grid, prefixes, answers, pad_id, image_token_id))))
        out[pid] = round(float(np.mean(vals)), 4)
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m annotate.demo.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(DEMO_DIR), help="output folder (default: the bundled annotate/demo/model)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", type=int, default=1500, help="distinct training scenes")
    p.add_argument("--corpus-scenes", type=int, default=4000, help="scenes whose strategies train the tokenizer")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--render-size", type=int, nargs=2, default=(800, 450), metavar=("W", "H"),
                   help="training render size (16:9; the model input is 224x112 either way)")
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--continue-from", default=None, metavar="DIR",
                   help="start from a saved demo model (its tokenizer and weights) instead of random weights")
    p.add_argument("--eval-frames", type=int, default=96, help="held-out scenes measured at the end")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    train(parse_args(argv))


if __name__ == "__main__":
    main()
