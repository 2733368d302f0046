"""Listing nuScenes CAM_FRONT key frames: realad's reader vs the official devkit, on trainval-shaped tables.

    .venv/bin/python -m bench.nuscenes_reader [--scale 0.05]

Writes a synthetic table set shaped like v1.0-trainval (34,149 samples x 78 sample_data each = 2.7M
records at --scale 1; 12 sensor channels, camera sweeps between key frames) to a temp folder, then lists
every sample's front frame three ways, each in a fresh subprocess (wall time and peak RSS of the child,
Linux /proc):
  devkit   NuScenes(version, dataroot) + walk scenes through sample.next   (the baseline)
  plain    json.load of sample_data then one filtering pass                (the light reader without the hook)
  realad   open_source("nuscenes", ...).frames()                           (object_hook drops records while parsing)
The three must list the same keys in the same order; the script checks that before printing ratios.
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image

from annotate.demo.nuscenes_layout import write_nuscenes_layout

TRAINVAL_SAMPLES = 34_149
SAMPLES_PER_SCENE = 40
CHANNELS = ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
            "LIDAR_TOP", "RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT"]
# Non-key records per key-frame interval: 6*(1+6) + (1+10) + 5*(1+4) = 78 records per sample (trainval: ~77).
SWEEPS = {"CAM": 6, "LIDAR": 10, "RADAR": 4}

RUNNERS = {
    "devkit": """
from nuscenes.nuscenes import NuScenes
nusc = NuScenes(version="v1.0-trainval", dataroot=ROOT, verbose=False)
keys = []
for scene in sorted(nusc.scene, key=lambda s: s["name"]):
    tok = scene["first_sample_token"]
    while tok:
        s = nusc.get("sample", tok); nusc.get_sample_data_path(s["data"]["CAM_FRONT"]); keys.append(tok); tok = s["next"]
""",
    "plain": """
import json, os
d = os.path.join(ROOT, "v1.0-trainval")
load = lambda n: json.load(open(os.path.join(d, n + ".json")))
front = {s["token"] for s in load("sensor") if s["channel"] == "CAM_FRONT"}
calib = {c["token"] for c in load("calibrated_sensor") if c["sensor_token"] in front}
index = {r["sample_token"]: r for r in load("sample_data") if r["is_key_frame"] and r["calibrated_sensor_token"] in calib}
samples = {s["token"]: s for s in load("sample")}
keys = []
for scene in sorted(load("scene"), key=lambda s: s["name"]):
    tok = scene["first_sample_token"]
    while tok:
        os.path.join(ROOT, index[tok]["filename"]); keys.append(tok); tok = samples[tok]["next"]
""",
    "realad": """
from annotate.sources import open_source
keys = [f.key for f in open_source("nuscenes", ROOT, version="v1.0-trainval").frames()]
""",
}
# Peak RSS from VmHWM: ru_maxrss would report the parent's high-water mark, which survives fork + exec.
FOOTER = """
hwm_kb = int(next(line for line in open("/proc/self/status") if line.startswith("VmHWM")).split()[1])
print(json.dumps({"seconds": time.perf_counter() - T0, "peak_rss_mb": hwm_kb / 1024, "keys": keys}))
"""


def write_tables(root: Path, n_samples: int, ego_poses: bool = False) -> None:
    """A trainval-shaped table set: the small tables from write_nuscenes_layout, big ones synthesised.

    ``ego_poses=True`` (``bench.reference``) gives every sample_data record its own ego pose on a
    drive that turns left and right, and LIDAR_TOP the real car's calibration, as in trainval.
    """
    write_nuscenes_layout(root, [[Image.new("RGB", (16, 9))]], version="v1.0-trainval", seed=0)
    tdir = root / "v1.0-trainval"
    log_token = json.loads((tdir / "log.json").read_text())[0]["token"]
    sensors = [{"token": f"sensor{i:02d}", "channel": c, "modality": c.split("_")[0].lower().replace("cam", "camera")}
               for i, c in enumerate(CHANNELS)]
    calibs = [{"token": f"calib{i:02d}", "sensor_token": s["token"], "translation": [0, 0, 0],
               "rotation": [1, 0, 0, 0], "camera_intrinsic": []} for i, s in enumerate(sensors)]
    if ego_poses:
        from annotate.demo.nuscenes_layout import LIDAR
        lidar = CHANNELS.index(LIDAR["channel"])
        calibs[lidar].update(translation=LIDAR["translation"], rotation=LIDAR["rotation"])
    scenes, samples, sample_data, poses = [], [], [], []
    n_scenes = max(1, n_samples // SAMPLES_PER_SCENE)
    for sc in range(n_scenes):
        toks = [f"s{sc:05d}_{j:03d}" for j in range(SAMPLES_PER_SCENE)]
        scenes.append({"token": f"scene{sc:05d}", "log_token": log_token, "nbr_samples": len(toks),
                       "first_sample_token": toks[0], "last_sample_token": toks[-1], "name": f"scene-{sc:04d}",
                       "description": ""})
        for j, tok in enumerate(toks):
            ts = 10**15 + sc * 10**9 + j * 500_000
            samples.append({"token": tok, "timestamp": ts, "prev": toks[j - 1] if j else "",
                            "next": toks[j + 1] if j + 1 < len(toks) else "", "scene_token": f"scene{sc:05d}"})
            for ci, channel in enumerate(CHANNELS):
                for k in range(1 + SWEEPS[channel.split("_")[0]]):
                    pose_token = ""
                    if ego_poses:  # 8 m/s along a heading that turns at +-0.2 rad/s, switching every 10 s
                        pose_token, t_s = f"e{tok}_{ci}_{k}", (j * 500_000 + k * 1000) / 1e6
                        yaw = 0.2 * (t_s if (sc + int(t_s // 10)) % 2 else -t_s)
                        poses.append({"token": pose_token, "timestamp": ts + k * 1000,
                                      "translation": [8 * t_s * math.cos(yaw / 2), 8 * t_s * math.sin(yaw / 2), 0.0],
                                      "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]})
                    sample_data.append({
                        "token": f"{tok}_{ci}_{k}", "sample_token": tok, "ego_pose_token": pose_token,
                        "calibrated_sensor_token": f"calib{ci:02d}", "timestamp": ts + k * 1000,
                        "fileformat": "jpg", "is_key_frame": k == 0, "height": 900, "width": 1600,
                        "filename": f"{'samples' if k == 0 else 'sweeps'}/{channel}/{tok}_{k}.jpg",
                        "prev": "", "next": ""})
    for name, records in (("sensor", sensors), ("calibrated_sensor", calibs), ("scene", scenes),
                          ("sample", samples), ("sample_data", sample_data), ("sample_annotation", []),
                          ("instance", []), ("ego_pose", poses)):
        (tdir / f"{name}.json").write_text(json.dumps(records))


def run(name: str, root: Path, runners: dict[str, str] | None = None, footer: str = FOOTER) -> dict:
    """Run one reader in a fresh process (so its peak RSS is its own); its last stdout line is its result."""
    body = (runners or RUNNERS)[name]
    code = f"import json, time\nT0 = time.perf_counter()\nROOT = {str(root)!r}\n" + body + footer
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def print_table(results: dict[str, dict], first: str = "reader") -> None:
    """Seconds and peak memory of each reader, and both as ratios of the devkit's."""
    base = results["devkit"]
    print(f"{first:8} {'seconds':>8} {'peak MiB':>9} {'time vs devkit':>15} {'memory vs devkit':>17}")
    for name, r in results.items():
        print(f"{name:8} {r['seconds']:8.2f} {r['peak_rss_mb']:9.0f} {r['seconds'] / base['seconds']:14.2f}x "
              f"{r['peak_rss_mb'] / base['peak_rss_mb']:16.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.05, help="fraction of v1.0-trainval's size (1 = full)")
    args = parser.parse_args()
    n_samples = max(SAMPLES_PER_SCENE, int(TRAINVAL_SAMPLES * args.scale))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_tables(root, n_samples)
        size_mb = (root / "v1.0-trainval" / "sample_data.json").stat().st_size / 2**20
        print(f"tables written in {time.perf_counter() - t0:.1f}s; sample_data.json {size_mb:.0f} MiB")
        results = {name: run(name, root) for name in RUNNERS}
    keys = results["devkit"]["keys"]
    assert all(r["keys"] == keys for r in results.values()), "readers disagree"
    print(f"{len(keys)} frames listed, identical keys and order across readers")
    print_table(results)


if __name__ == "__main__":
    main()
