"""Benchmark: ``realad annotate --backend openai`` vs. a bare async client loop, against a real server.

    python -m bench.serve [--frames 48] [--concurrency 64] [--scaling 1,4,16,64] [--repeats 2]
    python -m bench.serve --quick                       # the CI form (8 frames)
    python -m bench.serve --server http://127.0.0.1:8000/v1 --frames 512 --device cuda --hf-model PATH  # vLLM on a GPU

Without ``--server`` it starts ``transformers serve`` of the bundled demo model on CPU on a free
loopback port (tests/fixtures/serving.py's launcher) and stops it at the end. The frames are the demo's
generated 1600x900 front-camera scenes in the nuScenes layout.

1. Throughput, measured in one run, interleaved ``--repeats`` times (best of each, the machine may
   be shared): (a) a bare loop on ``openai.AsyncOpenAI``, what a user would write: read each JPEG,
   decode it, encode it once as a JPEG data URL (quality 95, as ours: the script checks that the
   bytes are identical), send the strategy and the command prompt (image first, ``temperature
   0``, the same ``max_tokens``), at most ``--concurrency`` requests in flight, answers kept;
   (b) ``run_annotate`` with ``--backend openai`` at the same concurrency and one attempt per
   prompt (the same requests), which adds image prefetch, validation, the text encoder (loaded
   beforehand, as the model is excluded on both sides), store shards and the run record.
   Reports frames/s and the ratio ours/bare (target >= 0.9).
2. The in-process ``hf`` backend on the same frames (``--hf-model``, default the demo model;
   ``--batch-size``), model loaded beforehand: what serving buys or costs on this machine.
3. Scaling: ours at each ``--scaling`` concurrency.

On a CPU-only box ``transformers serve`` generates one request at a time, so concurrency buys
little there; on a GPU behind vLLM it is what keeps the batch full. Here the server and this
process share the CPU cores: each gets one torch thread (``--client-threads``; more threads than
cores makes both several times slower), and the text encoder's own time on the same strategies
is reported, because on a CPU-only box it competes with the server for the cores.
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import io
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from PIL import Image

import prompts
from annotate.engine import AnnotateConfig, run_annotate
from annotate.sources import open_source

JPEG_QUALITY = 95  # what the openai backend sends; checked against it below


def _data_url(path: str) -> str:
    with Image.open(path) as im:
        img = im.convert("RGB")
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=JPEG_QUALITY)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


async def _bare_async(url: str, model: str, paths: list[str], concurrency: int, max_tokens: int, api_key: str) -> list[str]:
    import openai

    texts = [prompts.load_prompt(prompts.STRATEGY).text, prompts.load_prompt(prompts.COMMAND).text]
    sem = asyncio.Semaphore(concurrency)
    async with openai.AsyncOpenAI(base_url=url, api_key=api_key, max_retries=0, timeout=600) as client:

        async def ask(image_url: str, text: str) -> str:
            async with sem:
                r = await client.chat.completions.create(
                    model=model, temperature=0, max_tokens=max_tokens,
                    messages=[{"role": "user", "content": [{"type": "image_url", "image_url": {"url": image_url}},
                                                           {"type": "text", "text": text}]}])
            return r.choices[0].message.content or ""

        async def frame(path: str) -> list[str]:
            image_url = await asyncio.to_thread(_data_url, path)  # decoded and encoded once, in a thread
            return list(await asyncio.gather(*(ask(image_url, t) for t in texts)))

        answers = await asyncio.gather(*(frame(p) for p in paths))
    return [a for pair in answers for a in pair]


def bare(url: str, model: str, paths: list[str], concurrency: int, max_tokens: int, api_key: str) -> float:
    t0 = time.perf_counter()
    out = asyncio.run(_bare_async(url, model, paths, concurrency, max_tokens, api_key))
    dt = time.perf_counter() - t0
    assert len(out) == 2 * len(paths)
    return dt


def ours(root: Path, store: Path, url: str, model: str | None, concurrency: int, max_tokens: int, encoder,
         api_key_env: str | None, frames: int) -> tuple[float, object]:
    cfg = AnnotateConfig(root=str(root), store=str(store), model=model, source="nuscenes", backend="openai",
                         source_options={"version": "v1.0-mini"}, max_attempts=1, progress=False, limit=frames,
                         backend_options={"servers": (url,), "concurrency": concurrency, "max_new_tokens": max_tokens,
                                          "api_key_env": api_key_env})
    t0 = time.perf_counter()
    summary = run_annotate(cfg, encoder=encoder)
    dt = time.perf_counter() - t0
    assert summary.processed == frames and summary.data_errors == 0, summary
    return dt, summary


def hf(root: Path, store: Path, backend, encoder, model: str, batch_size: int, max_tokens: int, frames: int) -> float:
    cfg = AnnotateConfig(root=str(root), store=str(store), model=model, source="nuscenes", backend="hf",
                         source_options={"version": "v1.0-mini"}, max_attempts=1, progress=False, limit=frames,
                         batch_size=batch_size, backend_options={"device": str(backend.device), "max_new_tokens": max_tokens})
    t0 = time.perf_counter()
    summary = run_annotate(cfg, backend=backend, encoder=encoder)
    assert summary.processed == frames, summary
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--concurrency", type=int, default=64)
    ap.add_argument("--scaling", default="1,4,16,64", help="concurrencies for the scaling table ('' to skip)")
    ap.add_argument("--repeats", type=int, default=2, help="alternate bare/ours this many times, keep the best")
    ap.add_argument("--max-tokens", type=int, default=256, help="max_tokens of every request (both sides)")
    ap.add_argument("--server", default=None, help="an existing server's /v1 URL (default: start transformers serve)")
    ap.add_argument("--model", default=None, help="served model name (default: the only one the server lists)")
    ap.add_argument("--api-key-env", default=None, help="environment variable holding the server's API key")
    ap.add_argument("--hf-model", default="demo", help="model for the in-process hf figure ('none' to skip)")
    ap.add_argument("--batch-size", type=int, default=8, help="hf backend batch size")
    ap.add_argument("--device", default="cpu", help="device of the hf figure and of the text encoder")
    ap.add_argument("--client-threads", type=int, default=1, help="torch threads of this process (0: torch's default)")
    ap.add_argument("--quick", action="store_true", help="CI form: 8 frames, one repeat, concurrency 1 and 16")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.repeats, args.scaling = 8, 1, "1,16"

    import torch

    from annotate.demo.run import write_demo_dataset
    from store.encoder import load_encoder

    if args.client_threads:
        torch.set_num_threads(args.client_threads)

    work = Path(tempfile.mkdtemp(prefix="realad-bench-serve-"))
    server = None
    try:
        root = work / "nuscenes"
        write_demo_dataset(root, args.frames)
        paths = [f.image_path for f in open_source("nuscenes", root, version="v1.0-mini").frames()][: args.frames]
        url = args.server
        if url is None:
            from tests.fixtures.serving import TransformersServe

            server = TransformersServe(log_path=work / "transformers-serve.log").start()
            url = server.url
        import openai

        api_key = os.environ.get(args.api_key_env, "") if args.api_key_env else "EMPTY"
        listed = [m.id for m in openai.OpenAI(base_url=url, api_key=api_key).models.list().data]
        model = args.model or (listed[0] if len(listed) == 1 else None)
        if model is None:
            raise SystemExit(f"the server lists several models ({', '.join(listed)}); pass --model")
        encoder = load_encoder("default", device=args.device)

        from annotate.backends import get_backend

        probe = get_backend("openai", None, servers=(url,), api_key_env=args.api_key_env)
        try:
            same = probe.prepare_image(Image.open(paths[0]).convert("RGB")).url == _data_url(paths[0])
        finally:
            probe.close()
        assert same, "the bare loop must send the very bytes the backend sends"

        # warm-up, both sides alike (ours: first-call costs of the encoder, DuckDB, the store)
        bare(url, model, paths[:4], 4, args.max_tokens, api_key)
        ours(root, work / "store-warm", url, args.model, 4, args.max_tokens, encoder, args.api_key_env,
             min(4, args.frames))
        bare_t, ours_t = [], []
        for r in range(args.repeats):
            bare_t.append(bare(url, model, paths, args.concurrency, args.max_tokens, api_key))
            t, summary = ours(root, work / f"store{r}", url, args.model, args.concurrency, args.max_tokens, encoder,
                              args.api_key_env, args.frames)
            ours_t.append(t)
        b, o = min(bare_t), min(ours_t)
        print(f"server {url} ({'transformers serve, demo model, CPU' if server else 'given'}), model {model}, "
              f"{args.frames} frames x 2 prompts, concurrency {args.concurrency}, max_tokens {args.max_tokens}, "
              f"best of {args.repeats}")
        print(f"{'loop':<42}{'seconds':>9}{'frames/s':>10}")
        print(f"{'bare openai.AsyncOpenAI loop':<42}{b:>9.2f}{args.frames / b:>10.2f}")
        print(f"{'realad annotate --backend openai':<42}{o:>9.2f}{args.frames / o:>10.2f}")
        ratio = b / o
        print(f"ratio ours/bare frames/s = {ratio:.3f} (target >= 0.9: {'PASS' if ratio >= 0.9 else 'MISS'}); "
              f"valid first try {summary.valid_first_try}/{summary.processed}")
        from store import open_store

        with open_store(work / f"store{args.repeats - 1}") as st:
            texts = st.sql("SELECT strategy_text FROM annotations WHERE strategy_valid").column(0).to_pylist()
        t0 = time.perf_counter()
        encoder.encode(texts)
        te = time.perf_counter() - t0
        print(f"  of which the text encoder alone on those {len(texts)} strategies: {te:.2f} s "
              f"({encoder.id}, {args.device}, {torch.get_num_threads()} CPU thread(s)); ours without it: "
              f"{b / max(o - te, 1e-9):.3f}x the bare loop")
        if args.hf_model != "none":
            backend = get_backend("hf", args.hf_model, device=args.device, batch_size=args.batch_size,
                                  max_new_tokens=args.max_tokens)
            hf(root, work / "store-hf-warm", backend, encoder, args.hf_model, args.batch_size, args.max_tokens,
               min(args.frames, args.batch_size))
            th = min(hf(root, work / f"store-hf{r}", backend, encoder, args.hf_model, args.batch_size,
                        args.max_tokens, args.frames) for r in range(args.repeats))
            print(f"{f'in-process hf backend ({args.hf_model}, batch {args.batch_size})':<42}{th:>9.2f}"
                  f"{args.frames / th:>10.2f}   served/in-process = {th / o:.3f}")
        if args.scaling:
            print("scaling of realad annotate --backend openai with --concurrency:")
            for c in (int(x) for x in args.scaling.split(",")):
                t, _ = ours(root, work / f"store-c{c}", url, args.model, c, args.max_tokens, encoder, args.api_key_env,
                            args.frames)
                print(f"  --concurrency {c:<4}{t:>9.2f} s {args.frames / t:>8.2f} frames/s")
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
