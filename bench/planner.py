"""Do ReAL-AD's SRI, TRI and HTD learn from the store? The paper's ablation (Table 3) on the demo world.

    python -m bench.planner [--quick] [--scenes N] [--seeds 3] [--epochs E] [--settings 0,1,2,3,7]
                            [--head NAME=VALUE ...] [--json out.json] [--work DIR]

1. World: ``--scenes`` generated demo scenes (held-out seeds: the demo VLM never trained on them), written as
   a nuScenes ``v1.0-mini`` layout whose ego poses follow each scene's commands (``annotate.demo.motion``),
   with 6 recorded future samples at 0.5 s after each key frame, as ``realad demo`` writes them.
2. Annotations: ``realad annotate ROOT --source nuscenes --model demo --store STORE`` in a subprocess: the
   normal path (the demo VLM, the paper's prompts, the default text encoder into the store).
3. Inputs, read per frame through a VAD-shaped pipeline (``results`` dicts keyed by ``sample_idx``) whose
   steps are a front-camera image loader, ``planner.transforms.LoadRealADAnnotations`` (strategy
   embedding, command one-hot, present) and the ground truth: the 6 future ego waypoints read back from
   the layout's recorded ego poses (LIDAR_TOP key frames, into the key frame's ego frame: x forward,
   y left), as VAD's converter reads nuScenes; per-step offsets as VAD trains on. The read-back is checked
   against the motion the scene was written with. Ego state: the current speed (what a CAN bus gives).
4. Planners: the same small image encoder (3 strided convolutions over a 96x48 image, pooled to a 2x4
   grid) plus an ego-state MLP give the ego query; ``planner.ReALADHead`` on top with the paper's
   settings (SRI, TRI, HTD on or off; setting 0 is VAD's MLP decoder without annotations). Every row
   gets the same inputs and the same training (Adam, ``--epochs`` over the training scenes, batch 32);
   the head's losses are the paper's (``loss_plan``, VAD's L1, standing in for the host's own loss).
5. Figures: L2 at 1 s, 2 s, 3 s and their mean on the held-out scenes, VAD's metric (the mean L2 over the
   waypoints up to that time), mean and spread (sample standard deviation) over ``--seeds`` seeds;
   parameters and forward+backward time each setting adds to the baseline planner, at batch 1 and 32
   (median of repeats, the settings taking turns, one thread).

Rows: settings 0 (baseline), 1 (+SRI), 2 (+TRI), 3 (+HTD) and 7 (all three); ``--settings 0,1,2,3,4,5,6,7`` runs
the whole table. ``--quick`` (CI): 40 scenes and 10 epochs: it runs every step, its figures say little.
"""
from __future__ import annotations

import argparse
import datetime as dt
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn

from annotate.demo import motion, scenes
from annotate.demo.nuscenes_layout import write_nuscenes_layout
from annotate.reference import quaternion_matrix
from planner import ReALADHead
from planner.losses import hier_kl
from planner.transforms import LoadRealADAnnotations

#: The paper's Table 3 settings: id -> (SRI, TRI, HTD).
SETTINGS: dict[int, tuple[bool, bool, bool]] = {
    0: (False, False, False), 1: (True, False, False), 2: (False, True, False), 3: (False, False, True),
    4: (True, True, False), 5: (True, False, True), 6: (False, True, True), 7: (True, True, True),
}
#: The rows run unless ``--settings`` says otherwise: the baseline, each module alone, all three.
ROWS = (0, 1, 2, 3, 7)
#: Scene seeds: the held-out range (the demo model trained on TRAIN_SEED_BASE + i), past bench.demo_quality's.
SEED_BASE = scenes.HELDOUT_SEED_BASE + 500_000
RENDER_SIZE = (800, 450)  # the demo VLM reads 224x112; the planner 96x48
IMAGE_SIZE = (96, 48)
HORIZON = motion.FUTURE_SAMPLES
STEP_S = motion.HORIZON_S / HORIZON
VERSION = "v1.0-mini"


# -- 1. the world --------------------------------------------------------------------------------------------------


def make_world(root: Path, n: int) -> tuple[list[str], list[scenes.Scene]]:
    """``n`` demo scenes as a nuScenes layout at ``root``; their sample tokens and scenes (images dropped)."""
    made, encoded = [], []
    for i in range(n):
        s = scenes.generate_scene(SEED_BASE + i, size=RENDER_SIZE)
        buf = io.BytesIO()
        s.image.save(buf, format="JPEG", quality=90)
        encoded.append([buf.getvalue()])
        s.image = None  # keep the bytes only: hundreds of decoded frames would not fit beside the training
        made.append(s)
    tokens = write_nuscenes_layout(root, encoded, version=VERSION, motions=[motion.ego_motion(s.commands) for s in made],
                                   lead_out_samples=HORIZON)
    return tokens, made


# -- 2. the annotations --------------------------------------------------------------------------------------------


def annotate(root: Path, store: Path, *, batch_size: int = 8) -> float:
    """``realad annotate`` with the demo model, as a user runs it; returns its wall time."""
    cmd = [sys.executable, "-c", "from annotate.cli import main; main()", "annotate", str(root), "--source",
           "nuscenes", "--version", VERSION, "--model", "demo", "--store", str(store), "--batch-size",
           str(batch_size), "--device", "cpu", "--quiet"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"bench.planner: realad annotate failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return time.perf_counter() - t0


# -- 3. the inputs, through a VAD-shaped pipeline -----------------------------------------------------------------


class Layout:
    """What the planner reads of the layout: each sample's front image and its LIDAR_TOP ego pose chain."""

    def __init__(self, root: Path) -> None:
        tables = {name: json.loads((root / VERSION / f"{name}.json").read_text())
                  for name in ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose")}
        channel = {s["token"]: s["channel"] for s in tables["sensor"]}
        sensor_of = {c["token"]: channel[c["sensor_token"]] for c in tables["calibrated_sensor"]}
        poses = {p["token"]: p for p in tables["ego_pose"]}
        self.root = root
        self.next = {s["token"]: s["next"] for s in tables["sample"]}
        self.image: dict[str, str] = {}
        self.pose: dict[str, dict] = {}
        for sd in tables["sample_data"]:
            if not sd["is_key_frame"]:
                continue
            ch = sensor_of[sd["calibrated_sensor_token"]]
            if ch == "CAM_FRONT":
                self.image[sd["sample_token"]] = sd["filename"]
            elif ch == "LIDAR_TOP":
                self.pose[sd["sample_token"]] = poses[sd["ego_pose_token"]]

    def future(self, token: str) -> np.ndarray:
        """(HORIZON, 2) future ego positions in the key frame's ego frame (x forward, y left); the last one
        repeated when the scene ends (VAD's converter masks those; these scenes always have the 6)."""
        p0 = self.pose[token]
        r0, t0 = quaternion_matrix(p0["rotation"]), np.asarray(p0["translation"], dtype=np.float64)
        out, tok = [], token
        for _ in range(HORIZON):
            tok = self.next[tok] or tok
            out.append((r0.T @ (np.asarray(self.pose[tok]["translation"]) - t0))[:2])
        return np.stack(out)


def load_image(results: dict) -> dict:
    """The pipeline's first step: the front-camera frame, as a float32 (3, H, W) array in [0, 1]."""
    with Image.open(results["img_filename"]) as im:
        arr = np.asarray(im.convert("RGB").resize(IMAGE_SIZE, Image.BILINEAR), dtype=np.float32) / 255.0
    results["img"] = np.ascontiguousarray(arr.transpose(2, 0, 1))
    return results


def load_inputs(root: Path, store: Path, tokens: list[str], made: list[scenes.Scene]) -> dict[str, torch.Tensor]:
    """Every frame's inputs and ground truth through the pipeline, stacked into tensors."""
    layout = Layout(root)
    pipeline = [load_image, LoadRealADAnnotations(store, key="nuscenes")]
    cols: dict[str, list] = {k: [] for k in ("img", "ego_state", "gt", "emb", "onehot", "present", "command_valid")}
    worst = 0.0
    for token, s in zip(tokens, made):
        positions = layout.future(token)
        written = np.array([motion.ego_motion(s.commands)(STEP_S * (k + 1))[:2] for k in range(HORIZON)])
        worst = max(worst, float(np.abs(positions - written).max()))
        results = {  # what VAD's get_data_info hands its pipeline, the fields a small planner needs
            "sample_idx": token, "img_filename": str(root / layout.image[token]),
            "ego_fut_trajs": np.diff(positions, axis=0, prepend=np.zeros((1, 2))).astype(np.float32),
            "ego_fut_masks": np.ones(HORIZON, dtype=np.float32),
            "ego_state": np.array([motion.speed_profile(s.commands)[0]], dtype=np.float32),
        }
        for step in pipeline:
            results = step(results)
        cols["img"].append(results["img"])
        cols["ego_state"].append(results["ego_state"])
        cols["gt"].append(results["ego_fut_trajs"])
        cols["emb"].append(results["realad_strategy_embedding"])
        cols["onehot"].append(results["realad_command_onehot"])
        cols["present"].append(results["realad_present"])
        cols["command_valid"].append(results["realad_command_index"].min() >= 0)
    if worst > 1e-3:
        raise SystemExit(f"bench.planner: the layout's recorded future differs from the written motion by {worst:.4f} m")
    return {k: torch.from_numpy(np.stack(v)) for k, v in cols.items()}


# -- 4. the planners -----------------------------------------------------------------------------------------------


class SmallPlanner(nn.Module):
    """A small image encoder + ego-state MLP -> ego query; ``ReALADHead`` with one of the paper's settings."""

    def __init__(self, setting: int, dim: int = 64, text_dim: int = 384, head: dict | None = None) -> None:
        super().__init__()
        sri, tri, htd = SETTINGS[setting]
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d((2, 4)), nn.Flatten(), nn.Linear(32 * 8, dim))
        self.ego = nn.Sequential(nn.Linear(1, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.head = ReALADHead(query_dim=dim, text_dim=text_dim, use_sri=sri, use_tri=tri, use_htd=htd, **(head or {}))

    def forward(self, batch: dict[str, torch.Tensor], gt: bool = True):
        ego = self.encoder(batch["img"] * 2 - 1) + self.ego(batch["ego_state"] / 10)
        return self.head(ego, batch["emb"], batch["onehot"], batch["gt"] if gt else None,
                         gt_mask=torch.ones_like(batch["gt"][..., 0]) if gt else None, present=batch["present"])


def l2_at(pred_offsets: torch.Tensor, gt_offsets: torch.Tensor) -> dict[str, float]:
    """VAD's L2 (the ST-P3 form): per horizon, the mean over the waypoints up to it of the distance between
    predicted and true positions, averaged over samples; and the mean of the three."""
    err = (pred_offsets.cumsum(-2) - gt_offsets.cumsum(-2)).norm(dim=-1)  # (N, T)
    per_step = int(round(1 / STEP_S))
    out = {f"l2_{s}s": float(err[:, : s * per_step].mean(dim=1).mean()) for s in (1, 2, 3)}
    out["l2_avg"] = (out["l2_1s"] + out["l2_2s"] + out["l2_3s"]) / 3
    return out


def train_one(setting: int, seed: int, data: dict, train: torch.Tensor, test: torch.Tensor, epochs: int,
              batch_size: int = 32, lr: float = 2e-3, head: dict | None = None) -> dict[str, float]:
    """Train one planner on ``train`` rows; its L2 on ``test`` rows and its last training loss."""
    torch.manual_seed(seed)
    model = SmallPlanner(setting, text_dim=data["emb"].shape[1], head=head)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    order = torch.Generator().manual_seed(seed)
    steps = epochs * max(1, (len(train) + batch_size - 1) // batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    model.train()
    last = float("nan")
    for _ in range(epochs):
        perm = train[torch.randperm(len(train), generator=order)]
        for i in range(0, len(perm), batch_size):
            idx = perm[i:i + batch_size]
            loss = model({k: v[idx] for k, v in data.items()}).loss
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            last = float(loss.detach())
    held = {k: v[test] for k, v in data.items()}
    with torch.no_grad():
        model.eval()
        out = {**l2_at(model(held, gt=False).fine, data["gt"][test]), "train_loss": last}
        if SETTINGS[setting][2]:  # the HTD: how far its latent carries the future (a diagnosis, not a figure)
            model.train()  # with the ground truth, the latent is drawn from the "future" distributions
            posterior = model(held)
            out["l2_avg_future_latent"] = l2_at(posterior.fine, data["gt"][test])["l2_avg"]
            cur, fut, cfg = posterior.htd.current, posterior.htd.future, model.head.config
            out["hier_kl"] = float(hier_kl((cur["coarse"][0], cur["fine"][0]), (cur["coarse"][1], cur["fine"][1]),
                                           (fut["coarse"][0], fut["fine"][0]), (fut["coarse"][1], fut["fine"][1]),
                                           beta_c=cfg.beta_c, beta_f=cfg.beta_f))  # unweighted by lambda_kl
    return out


def costs(settings: list[int], data: dict, batch: int, repeats: int,
          head: dict | None = None) -> dict[int, dict[str, float]]:
    """Per setting, parameters and the median forward+backward milliseconds of one training call at ``batch``.

    The settings take turns, one call each per round, so that a change of load on a shared machine falls on
    all of them alike."""
    torch.manual_seed(0)
    models = {s: SmallPlanner(s, text_dim=data["emb"].shape[1], head=head).train() for s in settings}
    rows = torch.arange(batch) % len(data["gt"])
    b = {k: v[rows] for k, v in data.items()}
    times: dict[int, list[float]] = {s: [] for s in settings}
    for r in range(repeats + 2):
        for s, model in models.items():
            t0 = time.perf_counter()
            model(b).loss.backward()
            if r >= 2:  # two warm-up rounds
                times[s].append((time.perf_counter() - t0) * 1e3)
            model.zero_grad(set_to_none=True)
    return {s: {"params": sum(p.numel() for p in models[s].parameters()), "ms": statistics.median(times[s])}
            for s in settings}


# -- 5. the table --------------------------------------------------------------------------------------------------


def _ms(v: float, base: float) -> str:
    return f"{v:.1f} ({v - base:+.1f})"


def table(rows: list[dict]) -> str:
    """One markdown table: setting, modules, L2 mean ± spread over seeds, added parameters and time."""
    base = next(r for r in rows if r["setting"] == 0)
    lines = ["| setting | SRI | TRI | HTD | L2 1 s (m) | L2 2 s (m) | L2 3 s (m) | L2 avg (m) | params (added) | "
             "fwd+bwd ms, batch 1 (added) | fwd+bwd ms, batch 32 (added) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        sri, tri, htd = ("yes" if f else "" for f in SETTINGS[r["setting"]])
        l2 = " | ".join(f"{r[k]['mean']:.3f} ± {r[k]['sd']:.3f}" for k in ("l2_1s", "l2_2s", "l2_3s", "l2_avg"))
        lines.append(f"| {r['setting']} | {sri} | {tri} | {htd} | {l2} | {r['params']:,} ({r['params'] - base['params']:+,}) | "
                     f"{_ms(r['ms_b1'], base['ms_b1'])} | {_ms(r['ms_b32'], base['ms_b32'])} |")
    return "\n".join(lines)


def _value(text: str) -> int | float | bool | str:
    """A ``--head`` value: an int, a float, true/false, or the string itself."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def _summary(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values), "sd": statistics.stdev(values) if len(values) > 1 else 0.0,
            "runs": values}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.planner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="CI size: 40 scenes, settings 0-3 and 7, a few epochs")
    ap.add_argument("--scenes", type=int, default=None, help="generated scenes (default 480; quick 40)")
    ap.add_argument("--test-share", type=float, default=0.25, help="share of the scenes held out for the figures")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default 30; quick 10)")
    ap.add_argument("--settings", default=None, help="comma-separated setting ids of Table 3 (default 0,1,2,3,7; 0,1,2,3,4,5,6,7 for all)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per batch size (default 20; quick 5)")
    ap.add_argument("--head", action="append", default=[], metavar="NAME=VALUE",
                    help="a planner.ReALADConfig setting for every row, e.g. --head gru_init=linear --head lambda_kl=0")
    ap.add_argument("--work", default=None, help="folder for the layout and the store (default: a temporary one)")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args(argv)
    n = args.scenes or (40 if args.quick else 480)
    epochs = args.epochs or (10 if args.quick else 30)
    repeats = args.repeats or (5 if args.quick else 20)
    settings = [int(s) for s in args.settings.split(",")] if args.settings else list(ROWS)
    head = {name: _value(v) for name, v in (opt.split("=", 1) for opt in args.head)}
    if 0 not in settings:
        settings.insert(0, 0)  # the baseline every figure is compared with
    torch.set_num_threads(1)  # 2 shared cores: one thread gives steadier times, and leaves one to the rest

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-planner-"))
    root, store, listing = work / "nuscenes", work / "store", work / "bench-planner.json"
    t0 = time.perf_counter()
    if listing.exists() and (store / "manifest.json").exists():  # --work of an earlier run: the same world
        seeds = json.loads(listing.read_text())
        tokens = list(seeds)
        made = [scenes.generate_scene(seed, size=(64, 32)) for seed in seeds.values()]  # same seed, same commands
        n = len(tokens)
        print(f"reusing the {n} scenes and the store in {work}")
    else:
        tokens, made = make_world(root, n)
        print(f"{n} demo scenes written as a nuScenes layout in {time.perf_counter() - t0:.0f} s ({root})")
        secs = annotate(root, store)
        print(f"annotated by `realad annotate --model demo` in {secs:.0f} s ({n / secs:.2f} frames/s) into {store}")
        listing.write_text(json.dumps({t: s.seed for t, s in zip(tokens, made)}) + "\n")
    t1 = time.perf_counter()
    data = load_inputs(root, store, tokens, made)
    valid = float(data["command_valid"].float().mean())
    print(f"inputs of {len(tokens)} frames read through the pipeline (LoadRealADAnnotations) in "
          f"{time.perf_counter() - t1:.1f} s; valid stored commands {valid:.0%}")
    del data["command_valid"]

    n_test = max(1, int(round(n * args.test_share)))
    train, test = torch.arange(n - n_test), torch.arange(n - n_test, n)
    results = {}
    for setting in settings:
        runs = [train_one(setting, seed, data, train, test, epochs, head=head) for seed in range(args.seeds)]
        results[setting] = {k: _summary([r[k] for r in runs]) for k in runs[0]}
        line = f"setting {setting} {SETTINGS[setting]}: L2 avg {results[setting]['l2_avg']['mean']:.3f} ± " \
               f"{results[setting]['l2_avg']['sd']:.3f} m"
        if "hier_kl" in results[setting]:
            line += (f"; decoding the 'future' latent instead: {results[setting]['l2_avg_future_latent']['mean']:.3f} m, "
                     f"KL(current || future) {results[setting]['hier_kl']['mean']:.4f}")
        print(f"{line} ({time.perf_counter() - t0:.0f} s so far)", flush=True)
    c1, c32 = costs(settings, data, 1, repeats, head), costs(settings, data, 32, repeats, head)
    rows = [{"setting": s, "params": c1[s]["params"], "ms_b1": c1[s]["ms"], "ms_b32": c32[s]["ms"], **results[s]}
            for s in settings]
    out = {
        "date": dt.date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores, torch "
        f"{torch.__version__}, 1 thread", "scenes": n, "train": len(train), "test": len(test), "seeds": args.seeds,
        "epochs": epochs, "head": head, "valid_commands": valid, "rows": rows, "seconds": time.perf_counter() - t0,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nbench.planner: {n} demo scenes ({len(train)} train / {len(test)} held out), {args.seeds} seeds, "
          f"{epochs} epochs; L2 mean ± sd over seeds; params and times vs setting 0\n{table(rows)}\n"
          f"({out['seconds']:.0f} s in all)")
    return out

if __name__ == "__main__":
    main()
