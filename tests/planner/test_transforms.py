"""planner.transforms.LoadRealADAnnotations on real stores: VAD-shaped and Bench2DriveZoo-shaped results
dicts, VAD's temporal queue (cached lookups), DataLoader workers under fork and spawn, missing keys,
and inside a real mmcv 2.x Compose built from config dicts (mmcv-lite + mmengine, the dev extra).

VAD's own stack (mmdet 2.x on mmcv-full 1.x) needs CUDA ops and does not install here: its registry and
Bench2DriveZoo's in-tree one are stand-ins (an mmengine Registry at the import path they have), named so.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from store_rows import ENCODER, expected_choices, expected_embedding, make_table
from torch.utils.data import DataLoader, Dataset

from planner.transforms import RESULT_KEYS, LoadRealADAnnotations, ResultsKeyError
from schemas import CATEGORIES, OPTIONS, onehot
from schemas.errors import RealadError
from store import StoreError, StoreWriter
from store.errors import MissingKeysError, PredicateError

REPO = Path(__file__).resolve().parents[2]
DIM = 24
# nuScenes sample tokens (32 hex digits), one scene of 12 frames
TOKENS = [hashlib.md5(f"sample-{i}".encode()).hexdigest() for i in range(12)]
# Bench2DriveZoo keys: f"{folder}_{frame_idx}", folder "v1/<clip>"
B2D_FOLDER = "v1/Accident_Town03_Route101_Weather23"
B2D_KEYS = [f"{B2D_FOLDER}_{i}" for i in range(0, 30, 5)]
INVALID = [TOKENS[3]]
ABSENT = hashlib.md5(b"never-annotated").hexdigest()


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("planner-store")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(TOKENS, DIM, invalid=INVALID))
    w.write(make_table(B2D_KEYS, DIM))
    return root


def vad_results(i: int) -> dict:
    """What VAD's VADCustomNuScenesDataset.get_data_info + pre_pipeline hand the pipeline (the fields
    that matter here, with VAD's names and types)."""
    return {
        "sample_idx": TOKENS[i], "scene_token": "scene-0001", "frame_idx": i, "prev_idx": TOKENS[i - 1] if i else "",
        "timestamp": 1533151603.5 + i / 2, "can_bus": np.zeros(18), "ego_fut_cmd": np.array([0.0, 0.0, 1.0]),
        "ego_fut_trajs": np.zeros((6, 2)), "ego_fut_masks": np.ones(6), "img_fields": [], "bbox3d_fields": [],
    }


def b2d_results(frame_idx: int) -> dict:
    """What Bench2DriveZoo's B2D_VAD_Dataset.get_data_info hands the pipeline: no sample_idx; folder,
    frame_idx (an int) and a 6-dim ego_fut_cmd."""
    return {
        "folder": B2D_FOLDER, "scene_token": B2D_FOLDER, "frame_idx": frame_idx, "timestamp": frame_idx / 10,
        "ego_fut_cmd": np.eye(6)[3], "ego_fut_trajs": np.zeros((6, 2)), "img_fields": [],
    }


def check_fields(results: dict, key: str, *, prefix: str = "realad_") -> None:
    """The added fields against what store_rows wrote for ``key`` (recomputed, not read back)."""
    emb, oh, idx, present = (results[prefix + n] for n in ("strategy_embedding", "command_onehot", "command_index",
                                                           "present"))
    assert isinstance(emb, np.ndarray) and emb.dtype == np.float32 and emb.shape == (DIM,)
    assert oh.dtype == np.float32 and oh.shape == (12,)
    assert idx.dtype == np.int64 and idx.shape == (4,)
    assert present.dtype == np.bool_ and present.shape == () and bool(present)
    if key in INVALID:  # stored, but the answers failed validation: zeros and -1, still present
        assert not emb.any() and not oh.any() and idx.tolist() == [-1] * 4
        return
    choices = expected_choices(key)
    np.testing.assert_array_equal(emb, expected_embedding(key, DIM))
    np.testing.assert_array_equal(oh, onehot(choices).astype(np.float32))
    assert idx.tolist() == [OPTIONS[c].index(choices[c]) for c in CATEGORIES]


def test_vad_results(store_path):
    t = LoadRealADAnnotations(str(store_path), key="nuscenes")
    for i in (0, 3, 11):
        r = vad_results(i)
        out = t(r)
        assert out is r  # in place, as mmdet steps do
        check_fields(out, TOKENS[i])
        assert out["ego_fut_cmd"].shape == (3,)  # the planner's own fields untouched
    assert set(RESULT_KEYS) <= set(out)


def test_bench2drive_results(store_path):
    t = LoadRealADAnnotations(store_path, key="bench2drive")
    for f in (0, 25):
        out = t(b2d_results(f))
        check_fields(out, f"{B2D_FOLDER}_{f}")
        assert out["ego_fut_cmd"].shape == (6,)
    # numpy ints (what a pickled info may hold) give the same key
    check_fields(t(b2d_results(np.int64(10))), f"{B2D_FOLDER}_10")


def token_key(results: dict) -> str:
    """A callable key, as for mmdet3d 1.x (module level: it pickles for spawn workers)."""
    return results["token"]


def test_callable_key_and_prefix_and_columns(store_path):
    t = LoadRealADAnnotations(store_path, key=token_key, prefix="ann_",
                              columns=("strategy_embedding", "command_onehot", "command_index", "strategy_valid",
                                       "command_valid", "strategy_text"))
    out = t({"token": TOKENS[5], "sample_idx": 5})
    check_fields(out, TOKENS[5], prefix="ann_")
    assert bool(out["ann_strategy_valid"]) and bool(out["ann_command_valid"])
    assert out["ann_strategy_text"] == f"Drive carefully near {TOKENS[5]}."
    out = t({"token": TOKENS[3]})
    assert not bool(out["ann_strategy_valid"]) and out["ann_strategy_text"] == ""


def test_vad_queue_lookups_are_cached(store_path):
    """VAD runs the pipeline on up to 4 frames per sample (its temporal queue): each frame is read from
    the store once per process, then served from the cache as copies."""
    t = LoadRealADAnnotations(store_path, key="nuscenes")
    calls = 0
    for index in range(len(TOKENS)):
        for i in range(max(0, index - 3), index + 1):  # the queue of sample `index`
            t(vad_results(i))
            calls += 1
    assert (t.misses, t.hits) == (len(TOKENS), calls - len(TOKENS))
    # a served array is a copy: a later step changing it in place leaves the cache as it was
    first = t(vad_results(0))
    first["realad_strategy_embedding"] += 1
    first["realad_command_index"][:] = 7
    check_fields(t(vad_results(0)), TOKENS[0])
    # a bounded cache evicts the oldest frame
    small = LoadRealADAnnotations(store_path, key="nuscenes", cache_size=2)
    for i in (0, 1, 2, 0):
        small(vad_results(i))
    assert (small.misses, small.hits) == (4, 0)


def test_missing_key_is_one_clear_error(store_path):
    t = LoadRealADAnnotations(store_path, key="nuscenes")
    r = vad_results(0)
    r["sample_idx"] = ABSENT
    with pytest.raises(MissingKeysError) as exc:
        t(r)
    assert isinstance(exc.value, RealadError) and isinstance(exc.value, KeyError)
    msg = str(exc.value)
    assert ABSENT in msg and "results['sample_idx']" in msg and str(store_path) in msg and "missing='mask'" in msg
    assert "\n" not in msg and exc.value.missing == [ABSENT]
    # Bench2DriveZoo: the key built from folder and frame_idx is named
    t2 = LoadRealADAnnotations(store_path, key="bench2drive")
    with pytest.raises(MissingKeysError, match=f"'{B2D_FOLDER}_7'.*results\\['folder'\\], results\\['frame_idx'\\]"):
        t2(b2d_results(7))


def test_missing_mask(store_path):
    t = LoadRealADAnnotations(store_path, key="nuscenes", missing="mask")
    r = vad_results(0)
    r["sample_idx"] = ABSENT
    out = t(r)
    assert not bool(out["realad_present"]) and out["realad_present"].dtype == np.bool_
    assert out["realad_strategy_embedding"].shape == (DIM,) and not out["realad_strategy_embedding"].any()
    assert not out["realad_command_onehot"].any() and out["realad_command_index"].tolist() == [-1] * 4
    check_fields(t(vad_results(1)), TOKENS[1])  # stored frames as usual


def test_where_selects(store_path):
    """``where`` runs once per process; frames whose annotation fails it count as absent."""
    masked = LoadRealADAnnotations(store_path, key="nuscenes", where="command_valid", missing="mask")
    assert not bool(masked(vad_results(3))["realad_present"])  # TOKENS[3] is stored, invalid
    check_fields(masked(vad_results(4)), TOKENS[4])
    strict = LoadRealADAnnotations(store_path, key="nuscenes", where="command_valid")
    with pytest.raises(MissingKeysError, match="failing where='command_valid'"):
        strict(vad_results(3))


def test_results_without_the_key_field(store_path):
    t = LoadRealADAnnotations(store_path, key="nuscenes")
    with pytest.raises(ResultsKeyError, match=r"reads results\['sample_idx'\].*no 'sample_idx'") as exc:
        t(b2d_results(0))  # a Bench2DriveZoo dict given to the nuScenes key
    assert isinstance(exc.value, RealadError) and "\n" not in str(exc.value)
    with pytest.raises(ResultsKeyError, match="must be a str, got 3 .*results\\['token'\\]"):
        t({"sample_idx": 3})  # mmdet3d 1.x numbers samples
    with pytest.raises(ResultsKeyError, match="no 'frame_idx'"):
        LoadRealADAnnotations(store_path, key="bench2drive")({"folder": B2D_FOLDER})
    r = vad_results(0)
    t(r)
    with pytest.raises(ResultsKeyError, match="already has 'realad_strategy_embedding'"):
        t(r)  # the step twice in one pipeline


def test_refusals_at_construction(store_path, tmp_path):
    with pytest.raises(StoreError, match="not_there"):
        LoadRealADAnnotations(tmp_path / "not_there")
    with pytest.raises(PredicateError):
        LoadRealADAnnotations(store_path, where="no_such_column = 1")
    with pytest.raises(ValueError, match="missing must be one of"):
        LoadRealADAnnotations(store_path, missing="skip")
    with pytest.raises(ValueError, match="key must be a callable or one of"):
        LoadRealADAnnotations(store_path, key="waymo")
    with pytest.raises(ValueError, match="unknown annotation field"):
        LoadRealADAnnotations(store_path, columns=("strategy_embeddings",))
    with pytest.raises(RealadError, match="annotation set"):
        LoadRealADAnnotations(store_path, annotation_set="0123456789abcdef")


def test_pickles_settings_only(store_path):
    t = LoadRealADAnnotations(store_path, key="nuscenes")
    t(vad_results(0))
    assert t._store is not None
    back = pickle.loads(pickle.dumps(t))
    assert back._store is None and (back.hits, back.misses) == (0, 0) and back.set_id == t.set_id
    check_fields(back(vad_results(2)), TOKENS[2])
    assert len(pickle.dumps(t)) < 2000  # no arrays travel to spawn workers


class VADLikeDataset(Dataset):
    """VAD's prepare_train_data in miniature: the pipeline runs on each frame of a queue of up to 4
    (the sample and up to 3 earlier frames of its scene), and the last frame's fields are kept."""

    def __init__(self, pipeline: list) -> None:
        self.pipeline = pipeline

    def __len__(self) -> int:
        return len(TOKENS)

    def __getitem__(self, index: int) -> dict:
        queue = []
        for i in range(max(0, index - 3), index + 1):
            results = vad_results(i)
            for step in self.pipeline:
                results = step(results)
            queue.append(results)
        last = queue[-1]
        out = {k: torch.from_numpy(np.asarray(last[k])) for k in RESULT_KEYS}
        out["sample_idx"] = last["sample_idx"]
        out["pid"] = os.getpid()
        return out


def _check_batches(batches: list) -> None:
    seen = []
    for b in batches:
        assert b["realad_strategy_embedding"].shape[1:] == (DIM,) and b["realad_present"].dtype == torch.bool
        for j, key in enumerate(b["sample_idx"]):
            check_fields({k: b[k][j].numpy() for k in RESULT_KEYS}, key)
            seen.append(key)
    assert sorted(seen) == sorted(TOKENS)
    assert {int(p) for b in batches for p in b["pid"]} - {os.getpid()}, "items came from worker processes"


def dataloader_case(store_path: str, case: str) -> None:
    """One DataLoader of two workers over the store, as a training script runs it: ``fresh`` (each worker
    opens the store itself; fork or spawn), or ``after_parent_use`` (the parent looked frames up, its store
    open and a where-selection made through DuckDB, before the workers were forked: the children use the
    inherited arrays and open their own connection where they need one). The timeout turns a hang, the
    sign of a DuckDB connection carried across fork, into a failure."""
    if case == "after_parent_use":
        t = LoadRealADAnnotations(store_path, key="nuscenes", where="command_valid OR NOT command_valid")
        for i in range(len(TOKENS)):
            t(vad_results(i))
        assert t._store is not None
        loader = DataLoader(VADLikeDataset([t]), batch_size=3, num_workers=2, multiprocessing_context="fork",
                            timeout=120)
    else:
        context = case.removeprefix("fresh-")
        ds = VADLikeDataset([LoadRealADAnnotations(store_path, key="nuscenes", where="strategy_valid OR true")])
        loader = DataLoader(ds, batch_size=4, num_workers=2, multiprocessing_context=context, timeout=120)
    _check_batches(list(loader))


_DATALOADER_CHILD = textwrap.dedent("""
    import sys
    sys.path[:0] = [{planner!r}, {fixtures!r}]
    from test_transforms import dataloader_case
    dataloader_case(sys.argv[1], sys.argv[2])
    print("ok")
""").format(planner=str(REPO / "tests" / "planner"), fixtures=str(REPO / "tests" / "fixtures"))


# each in a fresh interpreter, as a training script is: the suite's own process holds what other tests
# left running (Ray's gRPC threads after ray.shutdown, servers' threads), which a fork inherits and which
# once crashed a forked worker (SIGSEGV) in a whole-suite run while the same test passed alone
@pytest.mark.parametrize("case", ["fresh-fork", pytest.param("fresh-spawn", marks=pytest.mark.slow),
                                  "after_parent_use"])  # spawn: fresh interpreters import torch
def test_dataloader_workers(store_path, case):
    proc = subprocess.run([sys.executable, "-c", _DATALOADER_CHILD, str(store_path), case], capture_output=True,
                          text=True, timeout=300, cwd=REPO, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


# -- registries and a real mmcv 2.x Compose ------------------------------------------------------------


def test_registered_in_mmengine_transforms():
    mmengine_registry = pytest.importorskip("mmengine.registry")
    from mmcv.transforms import TRANSFORMS

    import planner.transforms as pt

    assert TRANSFORMS is mmengine_registry.TRANSFORMS  # mmcv 2.x's registry is mmengine's
    assert mmengine_registry.TRANSFORMS in pt.REGISTRIES
    assert TRANSFORMS.get("LoadRealADAnnotations") is LoadRealADAnnotations


def test_inside_a_real_mmcv_compose(store_path):
    """A pipeline built from config dicts, as a config file gives it: our step, then mmcv's own ToTensor
    on what it added; and nested inside mmcv's TestTimeAug, as VAD nests steps in MultiScaleFlipAug3D."""
    pytest.importorskip("mmcv.transforms")
    from mmcv.transforms import Compose

    import planner.transforms  # noqa: F401  (registers the step, as a config's custom_imports does)

    train_pipeline = [
        dict(type="LoadRealADAnnotations", store=str(store_path), key="nuscenes", missing="mask"),
        dict(type="ToTensor", keys=list(RESULT_KEYS)),
    ]
    pipeline = Compose(train_pipeline)
    out = pipeline(vad_results(6))
    assert isinstance(out["realad_strategy_embedding"], torch.Tensor)
    check_fields({k: out[k].numpy() for k in RESULT_KEYS}, TOKENS[6])
    r = vad_results(6)
    r["sample_idx"] = ABSENT
    assert not bool(pipeline(r)["realad_present"])

    test_pipeline = [
        # TestTimeAug's transforms: stages in order, each a list of alternatives (one each here)
        dict(type="TestTimeAug", transforms=[
            [dict(type="LoadRealADAnnotations", store=str(store_path), key="bench2drive")],
            [dict(type="ToTensor", keys=list(RESULT_KEYS))],
        ]),
    ]
    out = Compose(test_pipeline)(b2d_results(20))
    # TestTimeAug gives each key as a list, one entry per augmentation (here one)
    check_fields({k: out[k][0].numpy() for k in RESULT_KEYS}, f"{B2D_FOLDER}_20")
    with pytest.raises(MissingKeysError, match=f"{B2D_FOLDER}_21"):
        Compose(test_pipeline)(b2d_results(21))


STANDIN_REGISTRY = "from mmengine.registry import Registry\nPIPELINES = Registry('pipeline')  # a stand-in\n"


def _run_with(tmp_path: Path, packages: dict[str, str], code: str) -> None:
    """Run ``code`` in a fresh interpreter with stand-in packages (path -> source) first on sys.path."""
    for rel, src in packages.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(src)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_registered_in_vad_and_bench2drivezoo_registries(tmp_path, store_path):
    """mmdet 2.x (VAD) has ``mmdet.datasets.builder.PIPELINES``; Bench2DriveZoo vendors its own ``mmcv``
    package with ``mmcv.datasets.builder.PIPELINES``. Both are stand-ins here (an mmengine Registry at
    their import paths, the stand-in ``mmcv`` first on the path as theirs is in their checkout); the step
    registers in both and in mmengine's, and builds from a config dict through each."""
    pytest.importorskip("mmengine.registry")
    _run_with(tmp_path, {"mmdet/__init__.py": "", "mmdet/datasets/__init__.py": "",
                         "mmdet/datasets/builder.py": STANDIN_REGISTRY,
                         "mmcv/__init__.py": "", "mmcv/datasets/__init__.py": "",
                         "mmcv/datasets/builder.py": STANDIN_REGISTRY}, f"""
        from mmdet.datasets.builder import PIPELINES as VAD_PIPELINES
        from mmcv.datasets.builder import PIPELINES as B2D_PIPELINES
        from mmengine.registry import TRANSFORMS
        import planner.transforms as pt
        assert pt.REGISTRIES == (VAD_PIPELINES, B2D_PIPELINES, TRANSFORMS), pt.REGISTRIES
        step = VAD_PIPELINES.build(dict(type='LoadRealADAnnotations', store={str(store_path)!r}, key='nuscenes'))
        assert step({{'sample_idx': {TOKENS[1]!r}}})['realad_present']
        step = B2D_PIPELINES.build(dict(type='LoadRealADAnnotations', store={str(store_path)!r}, key='bench2drive'))
        assert step({{'folder': {B2D_FOLDER!r}, 'frame_idx': 5}})['realad_present']
        """)


def test_plain_class_without_registries(tmp_path, store_path):
    _run_with(tmp_path, {}, f"""
        import sys
        for name in ('mmdet', 'mmcv', 'mmengine'):
            sys.modules[name] = None  # not importable
        import planner.transforms as pt
        assert pt.REGISTRIES == (), pt.REGISTRIES
        assert pt.LoadRealADAnnotations({str(store_path)!r})({{'sample_idx': {TOKENS[2]!r}}})['realad_present']
        """)
