"""docs/planner.md but its "The modules" section, run: its command, its Python blocks in order, and the blocks
marked ``<!-- run: NAME -->`` (lines that go into VAD's and Bench2DriveZoo's files) with VAD's names and tensor
shapes around them.

VAD (mmdet 2.x on mmcv-full 1.x with CUDA ops) cannot install here, so the code around the marked lines
is a stand-in, named as one: ``StandinVADHead`` keeps VADHead's planning part (its ego query, ``ego_feats``
of the ego-agent and ego-map queries side by side, its loss dict) with two linear maps in place of the
attention layers; ``StandinDC`` records what mmcv 1.x's DataContainer is given, and batches with
``default_collate`` as mmcv's ``collate`` does for ``stack=True, pad_dims=None``. The step, the head, the
store and the pipeline are the real ones.
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lanes import lane
from store_rows import ENCODER, make_table
from torch.utils.data import default_collate

from planner.transforms import RESULT_KEYS, LoadRealADAnnotations
from store import StoreWriter

REPO = Path(__file__).resolve().parents[2]
PAGE = (REPO / "docs" / "planner.md").read_text()
# "The modules" is tests/planner/test_docs.py's; this file runs the rest of the page
_before, _modules = PAGE.split("\n## The modules\n", 1)
DOC = _before + "\n## " + _modules.split("\n## ", 1)[1]
B2D_KEYS = [f"v1/ParkingExit_Town12_Route922_Weather12_{i}" for i in range(4)]


def blocks() -> list[tuple[str | None, str, str]]:
    """(marker name or None, language, code) of every fenced block, in order."""
    out = []
    for m in re.finditer(r"(?:<!-- run: ([\w-]+) -->\n)?```(\w+)\n(.*?)```", DOC, flags=re.S):
        out.append((m.group(1), m.group(2), m.group(3)))
    return out


def marked(name: str) -> str:
    found = [code for n, lang, code in blocks() if n == name]
    assert len(found) == 1, f"docs/planner.md has {len(found)} blocks marked {name!r}"
    return found[0]


def test_every_block_is_run_here():
    """Each block is bash (run by the fixture), unmarked Python (run in order) or marked with a name below."""
    names = {n for n, _, _ in blocks() if n}
    assert names == {"vad-config", "vad-format", "vad-forward-pts-train", "vad-simple-test-pts", "vad-head-init",
                     "vad-head-inject", "vad-head-decode", "vad-head-loss", "b2d-config", "b2d-head-init"}
    assert {lang for _, lang, _ in blocks()} == {"bash", "python"}


@pytest.fixture(scope="module")
@lane("slow")  # runs the page's `realad demo` (a whole annotate run of the demo VLM) in a subprocess
def workdir(tmp_path_factory):
    """The page's command, run as written, in a fresh folder; plus a small Bench2Drive-keyed store."""
    work = tmp_path_factory.mktemp("planner-doc")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    for _, lang, code in blocks():
        if lang != "bash":
            continue
        for line in code.strip().splitlines():
            proc = subprocess.run(line, shell=True, cwd=work, env=env, capture_output=True, text=True, timeout=900)
            assert proc.returncode == 0, f"{line}: {proc.stderr[-3000:]}"
    # the configs name stores under data/, relative to the planner's checkout (as its data_root is)
    (work / "data").mkdir()
    (work / "data" / "realad-store").symlink_to(work / "realad-demo" / "store")
    w = StoreWriter(work / "data" / "realad-b2d-store", embedding_dim=384, encoder_id=ENCODER, run_id="b2d")
    w.write(make_table(B2D_KEYS, 384))
    return work


@pytest.fixture
def in_workdir(workdir):
    old = os.getcwd()
    os.chdir(workdir)
    try:
        yield workdir
    finally:
        os.chdir(old)


def test_python_blocks_in_order(in_workdir):
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        for name, lang, code in blocks():
            if lang == "python" and name is None:
                exec(compile(code, "docs/planner.md", "exec"), ns)
    printed = out.getvalue()
    assert "(384,)" in printed and "True" in printed
    assert "'v1/Accident_Town03_Route101_Weather23_17'" in printed and "missing='mask'" in printed
    assert "False" in printed  # the masked frame
    assert isinstance(ns["pipeline"]({"sample_idx": ns["tokens"][0]})["realad_strategy_embedding"], torch.Tensor)


def _config(name: str) -> dict:
    ns: dict = {}
    exec(compile(marked(name), f"docs/planner.md:{name}", "exec"), ns)
    return ns


@pytest.mark.parametrize("name,key,results", [
    ("vad-config", "nuscenes", None),
    ("b2d-config", "bench2drive", {"folder": "v1/ParkingExit_Town12_Route922_Weather12", "frame_idx": 2}),
])
def test_config_blocks_build_the_step(in_workdir, name, key, results):
    """The config's entries build the real step through the registry (mmengine's here, VAD's / Bench2DriveZoo's
    there), reading the store the config names."""
    from mmengine.registry import TRANSFORMS

    cfg = _config(name)
    assert cfg["custom_imports"]["imports"] == ["planner.transforms"]
    __import__(cfg["custom_imports"]["imports"][0])
    assert set(cfg["realad_keys"]) <= set(RESULT_KEYS)
    step = TRANSFORMS.build(cfg["realad_step"])
    assert isinstance(step, LoadRealADAnnotations) and step.key == key
    if results is None:  # the demo store's frames
        results = {"sample_idx": sorted(__import__("json").load(open("realad-demo/nuscenes/ground_truth.json")))[0]}
    out = step(results)
    assert bool(out["realad_present"]) and out["realad_strategy_embedding"].shape == (384,)


class StandinDC:
    """A stand-in for mmcv 1.x's DataContainer: what it was given."""

    def __init__(self, data, stack=False, padding_value=0, cpu_only=False, pad_dims=2):
        self.data, self.stack, self.cpu_only, self.pad_dims = data, stack, cpu_only, pad_dims


def to_tensor(x):
    """mmdet's to_tensor on what the step gives (numpy arrays)."""
    assert isinstance(x, np.ndarray)
    return torch.from_numpy(x)


def formatted_batch(workdir: Path, n: int) -> dict[str, torch.Tensor]:
    """n demo frames through the documented data path: the step, the format block, collate."""
    import json

    tokens = sorted(json.load(open(workdir / "realad-demo" / "nuscenes" / "ground_truth.json")))[:n]
    step = LoadRealADAnnotations(workdir / "realad-demo" / "store", key="nuscenes")
    keys = _config("vad-config")["realad_keys"]
    items = []
    for tok in tokens:
        ns = {"results": step({"sample_idx": tok}), "DC": StandinDC, "to_tensor": to_tensor}
        exec(compile(marked("vad-format"), "docs/planner.md:vad-format", "exec"), ns)
        for k in keys:
            dc = ns["results"][k]
            assert isinstance(dc, StandinDC) and dc.stack and dc.pad_dims is None and not dc.cpu_only
        items.append(ns["results"])
    # mmcv's collate: stack=True with pad_dims=None is default_collate over the containers' tensors
    return {k: default_collate([it[k].data for it in items]) for k in keys}


class StandinVADHead:
    """VADHead's planning part around the documented lines (a stand-in: see the module doc)."""

    def __init__(self, init_block: str = "vad-head-init", embed_dims: int = 256, ego_fut_mode: int = 3) -> None:
        self.embed_dims, self.ego_fut_mode = embed_dims, ego_fut_mode
        exec(compile(marked(init_block), f"docs/planner.md:{init_block}", "exec"), {"self": self})
        torch.manual_seed(0)
        self.ego_query = torch.nn.Embedding(1, embed_dims)
        self.agent_interaction = torch.nn.Linear(embed_dims, embed_dims)  # VAD: ego_agent_decoder
        self.map_interaction = torch.nn.Linear(embed_dims, embed_dims)  # VAD: ego_map_decoder

    def parameters(self):
        for m in (self.realad, self.ego_query, self.agent_interaction, self.map_interaction):
            yield from m.parameters()

    def __call__(self, mlvl_feats, img_metas, prev_bev=None, only_bev=False, ego_his_trajs=None, ego_lcf_feat=None,
                 ego_fut_trajs=None, ego_fut_masks=None, ego_fut_cmd=None, realad_strategy_embedding=None,
                 realad_command_onehot=None, realad_present=None):
        batch = len(img_metas)
        ns = dict(locals(), ego_his_feats=self.ego_query.weight.unsqueeze(0).repeat(batch, 1, 1))
        ns["ego_query"] = ns["ego_his_feats"]
        exec(compile(marked("vad-head-inject"), "docs/planner.md:vad-head-inject", "exec"), ns)
        assert ns["ego_query"].shape == (batch, 1, self.embed_dims)
        ego_agent_query = self.agent_interaction(ns["ego_query"]).permute(1, 0, 2)  # VAD's decoders are (1, B, D)
        ego_map_query = self.map_interaction(ego_agent_query)
        ns["ego_feats"] = torch.cat([ego_agent_query.permute(1, 0, 2), ego_map_query.permute(1, 0, 2)], dim=-1)
        exec(compile(marked("vad-head-decode"), "docs/planner.md:vad-head-decode", "exec"), ns)
        return {"ego_fut_preds": ns["outputs_ego_trajs"], "realad_losses": ns["plan"].losses}

    def loss(self, preds_dicts: dict) -> dict:
        ns = {"preds_dicts": preds_dicts, "loss_dict": {"loss_plan_reg": preds_dicts["ego_fut_preds"].abs().mean()}}
        exec(compile(marked("vad-head-loss"), "docs/planner.md:vad-head-loss", "exec"), ns)
        return ns["loss_dict"]


def vad_ground_truth(batch: int, modes: int) -> dict[str, torch.Tensor]:
    """VAD's collated ground truth: ego_fut_trajs (B, 1, 6, 2), ego_fut_masks (B, 1, 1, 6), ego_fut_cmd (B, 1, 1, M)."""
    g = torch.Generator().manual_seed(1)
    cmd = torch.zeros(batch, 1, 1, modes)
    cmd[torch.arange(batch), 0, 0, torch.arange(batch) % modes] = 1
    return {"ego_fut_trajs": torch.randn(batch, 1, 6, 2, generator=g), "ego_fut_masks": torch.ones(batch, 1, 1, 6),
            "ego_fut_cmd": cmd}


def test_vad_training_path(workdir):
    """forward_pts_train's documented head call -> inject -> decode -> loss: shapes as VAD's, the paper's losses
    in VAD's loss dict, VAD's own planning loss kept, gradients through the head."""
    batch = 4
    head = StandinVADHead()
    ns = {"self": SimpleNamespace(pts_bbox_head=head), "pts_feats": [torch.zeros(batch, 6, 256, 2, 2)],
          "img_metas": [{}] * batch, "prev_bev": None, "ego_his_trajs": torch.zeros(batch, 1, 2, 2),
          "ego_lcf_feat": torch.zeros(batch, 1, 1, 9), **vad_ground_truth(batch, 3), **formatted_batch(workdir, batch)}
    exec(compile(marked("vad-forward-pts-train"), "docs/planner.md:vad-forward-pts-train", "exec"), ns)
    outs = ns["outs"]
    assert outs["ego_fut_preds"].shape == (batch, 3, 6, 2)  # VAD's (B, ego_fut_mode, fut_ts, 2)
    assert set(outs["realad_losses"]) == {"loss_sim", "loss_gt_recon", "loss_coarse", "loss_hier_kl"}  # no loss_plan
    losses = head.loss(outs)
    assert set(losses) == {"loss_plan_reg", *outs["realad_losses"]}
    total = sum(v for k, v in losses.items() if "loss" in k)  # mmdet's parse_losses
    total.backward()
    assert all(p.grad is not None for p in head.realad.sri.parameters())
    assert head.ego_query.weight.grad is not None


def test_vad_test_path(workdir):
    """simple_test_pts' documented head call: no ground truth, VAD's prediction shape, no losses."""
    head = StandinVADHead()
    ns = {"self": SimpleNamespace(pts_bbox_head=head), "x": [torch.zeros(1, 6, 256, 2, 2)], "img_metas": [{}],
          "prev_bev": None, "ego_his_trajs": torch.zeros(1, 1, 2, 2), "ego_lcf_feat": torch.zeros(1, 1, 1, 9),
          **formatted_batch(workdir, 1)}
    head.realad.eval()
    with torch.no_grad():
        exec(compile(marked("vad-simple-test-pts"), "docs/planner.md:vad-simple-test-pts", "exec"), ns)
    assert ns["outs"]["ego_fut_preds"].shape == (1, 3, 6, 2) and ns["outs"]["realad_losses"] == {}


def test_bench2drivezoo_head(workdir):
    """Bench2DriveZoo's head: 6 modes, the 6-dim ego_fut_cmd (command_near one-hot) as the mode mask."""
    batch = 3
    head = StandinVADHead("b2d-head-init", ego_fut_mode=6)
    outs = head(None, [{}] * batch, **vad_ground_truth(batch, 6), **formatted_batch(workdir, batch))
    assert outs["ego_fut_preds"].shape == (batch, 6, 6, 2) and "loss_hier_kl" in outs["realad_losses"]


def test_the_page_names_their_files_and_functions():
    """The file and function names the edits point at (read in hustvl/VAD and Bench2DriveZoo uniad/vad)."""
    for name in ("projects/configs/VAD/VAD_base_e2e.py", "projects/mmdet3d_plugin/datasets/pipelines/formating.py",
                 "projects/mmdet3d_plugin/VAD/VAD.py", "projects/mmdet3d_plugin/VAD/VAD_head.py",
                 "CustomDefaultFormatBundle3D", "CustomCollect3D", "MultiScaleFlipAug3D", "forward_train",
                 "forward_test", "forward_pts_train", "simple_test_pts", "ego_fut_decoder",
                 "adzoo/vad/configs/VAD/VAD_base_e2e_b2d.py", "mmcv/datasets/pipelines/formating.py",
                 "VADFormatBundle3D", "mmcv/models/detectors/VAD.py", "mmcv/models/dense_heads/VAD_head.py",
                 "command2hot", "ego_fut_mode=6"):
        assert name in PAGE, name
    assert sys.modules.get("planner.transforms") is not None
