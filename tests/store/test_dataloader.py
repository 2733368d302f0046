"""store.dataloader on real stores: items equal the store's values, in DataLoader workers under fork and
spawn, missing-key policies, and the wrapper on VAD-like and Bench2DriveZoo-like planner datasets."""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from store_rows import ENCODER, expected_choices, expected_embedding, make_table, set_fields
from torch.utils.data import DataLoader, Dataset, default_collate

from schemas import CATEGORIES, OPTIONS, onehot
from store import AnnotationSetError, MissingKeysError, StoreWriter, open_store
from store.dataloader import AnnotationDataset, WithAnnotations, collate

DIM = 16
KEYS = [f"tok{i:04d}" for i in range(40)]
INVALID = ["tok0003", "tok0017"]
ALL_FIELDS = ("strategy_embedding", "command_onehot", "command_index", "strategy_valid", "command_valid",
              "command_probs", "strategy_text")


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS[:25], DIM, invalid=INVALID))
    w.write(make_table(KEYS[25:], DIM))
    return root


def check_item(item, key):
    """An item's fields against what store_rows wrote for ``key`` (recomputed, not read back)."""
    assert item["key"] == key
    assert bool(item["present"])
    if key in INVALID:
        assert not bool(item["strategy_valid"]) and not bool(item["command_valid"])
        assert torch.count_nonzero(item["strategy_embedding"]) == 0
        assert item["command_index"].tolist() == [-1] * 4
        return
    choices = expected_choices(key)
    assert item["strategy_embedding"].dtype == torch.float32
    np.testing.assert_array_equal(item["strategy_embedding"].numpy(), expected_embedding(key, DIM))
    np.testing.assert_array_equal(item["command_onehot"].numpy(), onehot(choices).astype(np.float32))
    assert item["command_index"].tolist() == [OPTIONS[c].index(choices[c]) for c in CATEGORIES]
    assert item["command_index"].dtype == torch.int64
    assert bool(item["strategy_valid"]) and bool(item["command_valid"])


def test_items_equal_store_values(store_path):
    keys = KEYS[::-1]  # any order, across both shards
    ds = AnnotationDataset(store_path, keys, columns=ALL_FIELDS)
    assert len(ds) == len(keys)
    with open_store(store_path) as st:
        ref = st.lookup(keys, columns=["strategy_embedding", "command_onehot", "command_probs"])
    for i, k in enumerate(keys):
        item = ds[i]
        check_item(item, k)
        np.testing.assert_array_equal(item["command_probs"].numpy(), ref["command_probs"][i])
        np.testing.assert_array_equal(item["command_onehot"].numpy(), ref["command_onehot"][i])
        assert item["strategy_text"] == ("" if k in INVALID else f"Drive carefully near {k}.")
    # items are copies: changing one leaves the dataset as it was
    ds[0]["strategy_embedding"].fill_(7)
    check_item(ds[0], keys[0])


def test_default_collate_stacks(store_path):
    ds = AnnotationDataset(store_path, KEYS[:6], columns=ALL_FIELDS)
    batch = default_collate([ds[i] for i in range(6)])
    assert batch["strategy_embedding"].shape == (6, DIM)
    assert batch["command_onehot"].shape == (6, 12)
    assert batch["command_index"].shape == (6, 4)
    assert batch["present"].dtype == torch.bool and batch["present"].shape == (6,)
    assert batch["key"] == KEYS[:6] and len(batch["strategy_text"]) == 6


def dataloader_case(store_path: str, context: str) -> None:
    """A DataLoader of two workers over the store while the parent holds a live DuckDB connection on
    it: a dataset that carried one across fork would hang (DuckDB connections are not fork-safe); the
    loader's timeout turns a hang into a failure."""
    parent = open_store(store_path)
    assert parent.sql("SELECT count(*) AS n FROM annotations").column("n")[0].as_py() == len(KEYS)
    keys = KEYS[5:] + ["not-annotated"]
    ds = AnnotationDataset(store_path, keys, missing="mask")
    assert ds.loaded_in_pid == os.getpid()
    loader = DataLoader(ds, batch_size=4, num_workers=2, multiprocessing_context=context, timeout=120)
    seen = []
    for batch in loader:
        for j, key in enumerate(batch["key"]):
            item = {name: (v[j] if isinstance(v, torch.Tensor) else v[j]) for name, v in batch.items()}
            if key == "not-annotated":
                assert not bool(item["present"])
            else:
                check_item(item, key)
            seen.append(key)
    assert seen == keys
    parent.close()


_DATALOADER_CHILD = textwrap.dedent("""
    import sys
    sys.path[:0] = [{here!r}, {fixtures!r}]
    from test_dataloader import dataloader_case
    dataloader_case(sys.argv[1], sys.argv[2])
    print("ok")
""").format(here=str(Path(__file__).resolve().parent), fixtures=str(Path(__file__).resolve().parents[1] / "fixtures"))


# in a fresh interpreter, as a training script is: the suite's own process holds what other tests left
# running (Ray's gRPC threads after ray.shutdown, servers' threads), which a fork inherits (a forked
# planner worker once died of SIGSEGV in a whole-suite run while its test passed alone)
@pytest.mark.parametrize("context", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])  # spawn: fresh interpreters import torch
def test_dataloader_workers(store_path, context):
    proc = subprocess.run([sys.executable, "-c", _DATALOADER_CHILD, str(store_path), context], capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, HF_HUB_OFFLINE="1"))
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


def test_missing_error_names_keys(store_path):
    with pytest.raises(MissingKeysError) as exc:
        AnnotationDataset(store_path, KEYS[:3] + ["ghost-1", "ghost-2"])
    assert "ghost-1" in str(exc.value) and "2 of 5" in str(exc.value)
    assert exc.value.missing == ["ghost-1", "ghost-2"]


def test_missing_mask(store_path):
    ds = AnnotationDataset(store_path, ["ghost", KEYS[0]], missing="mask", columns=ALL_FIELDS)
    ghost = ds[0]
    assert not bool(ghost["present"]) and ghost["key"] == "ghost"
    assert torch.count_nonzero(ghost["strategy_embedding"]) == 0 and torch.count_nonzero(ghost["command_onehot"]) == 0
    assert ghost["command_index"].tolist() == [-1] * 4
    assert not bool(ghost["strategy_valid"]) and ghost["strategy_text"] == ""
    check_item(ds[1], KEYS[0])


def test_bad_arguments(store_path):
    with pytest.raises(ValueError, match="missing must be one of"):
        AnnotationDataset(store_path, KEYS[:2], missing="skip")
    with pytest.raises(ValueError, match="unknown annotation field"):
        AnnotationDataset(store_path, KEYS[:2], columns=["strategy_embedding", "nonsense"])
    with pytest.raises(TypeError, match="key 1"):
        AnnotationDataset(store_path, ["tok0000", 17])


def test_annotation_set_choice(tmp_path):
    w = StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS[:5], DIM, model_id="model/a"))
    w.write(make_table(KEYS[:5], DIM, model_id="model/b", salt="b"))
    with pytest.raises(AnnotationSetError, match="2 annotation sets"):
        AnnotationDataset(tmp_path, KEYS[:5])
    sid_b = set_fields(model_id="model/b")["annotation_set"]
    ds = AnnotationDataset(tmp_path, KEYS[:5], annotation_set=sid_b, columns=ALL_FIELDS)
    for i, k in enumerate(KEYS[:5]):
        np.testing.assert_array_equal(ds[i]["strategy_embedding"].numpy(), expected_embedding(k, DIM, salt="b"))
        assert ds[i]["strategy_text"] == f"Drive carefully near {k}b."


def test_pickle_round_trip(store_path):
    ds = AnnotationDataset(store_path, KEYS[:4])
    ds.row_of(KEYS[2])
    back = pickle.loads(pickle.dumps(ds))
    assert back._row_of is None and back.row_of(KEYS[2]) == 2
    check_item(back[3], KEYS[3])


# -- planner datasets --------------------------------------------------------------------------------


class VADLikeDataset(Dataset):
    """A nuScenes planner dataset the way VAD / UniAD hold it: ``data_infos`` with the sample token."""

    def __init__(self, tokens, substitute=None):
        self.data_infos = [{"token": t, "scene_token": "scene-1", "timestamp": 1000 + i} for i, t in enumerate(tokens)]
        self.substitute = substitute or {}  # index -> index actually returned (mmdet3d's _rand_another)

    def __len__(self):
        return len(self.data_infos)

    def __getitem__(self, index):
        index = self.substitute.get(index, index)
        info = self.data_infos[index]
        return {"img": torch.full((3, 4, 4), float(index)), "sample_idx": info["token"],
                "timestamp": info["timestamp"], "gt_boxes": torch.zeros(index % 3 + 1, 7)}


class B2DLikeDataset(Dataset):
    """A Bench2DriveZoo dataset: ``data_infos`` with ``folder`` = ``v1/<clip>`` and integer ``frame_idx``."""

    def __init__(self, clips, frames):
        self.data_infos = [{"folder": f"v1/{c}", "frame_idx": f} for c in clips for f in frames]

    def __len__(self):
        return len(self.data_infos)

    def __getitem__(self, index):
        info = self.data_infos[index]
        return {"img": torch.zeros(3, 2, 2), "folder": info["folder"], "frame_idx": info["frame_idx"]}


def sample_idx_of(item):
    """Key of a returned VAD-like item (module level, so it pickles under spawn)."""
    return item["sample_idx"]


@pytest.mark.slow  # DataLoader workers in spawned interpreters (each imports torch)
def test_with_annotations_vad(store_path):
    base = VADLikeDataset(KEYS[:10])
    ds = WithAnnotations(base, store_path, "nuscenes")
    assert len(ds) == 10
    for i in range(10):
        item = ds[i]
        assert torch.equal(item["img"], base[i]["img"]) and item["sample_idx"] == KEYS[i]
        check_item({k[len("realad_"):]: v for k, v in item.items() if k.startswith("realad_")}, KEYS[i])
    loader = DataLoader(ds, batch_size=5, num_workers=2, multiprocessing_context="spawn", collate_fn=collate, timeout=120)
    batches = list(loader)
    assert [k for b in batches for k in b["realad_key"]] == KEYS[:10]
    assert batches[0]["realad_strategy_embedding"].shape == (5, DIM)
    assert isinstance(batches[0]["gt_boxes"], list)  # variable size: left as a list
    np.testing.assert_array_equal(batches[1]["realad_strategy_embedding"][0].numpy(), expected_embedding(KEYS[5], DIM))


def test_with_annotations_bench2drive(tmp_path):
    clips = ["Accident_Town03_Route101_Weather23", "ParkingExit_Town12_Route922_Weather12"]
    frames = [0, 5, 10, 15]
    keys = [f"v1/{c}_{f}" for c in clips for f in frames]
    StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="b2d").write(make_table(keys[:-1], DIM))
    base = B2DLikeDataset(clips, frames)
    with pytest.raises(MissingKeysError, match=r"v1/ParkingExit_Town12_Route922_Weather12_15"):
        WithAnnotations(base, tmp_path, "bench2drive")
    ds = WithAnnotations(base, tmp_path, "bench2drive", missing="mask", prefix="vlm.")
    batch = default_collate([ds[i] for i in range(len(ds))])
    assert batch["vlm.key"] == keys
    assert batch["vlm.present"].tolist() == [True] * 7 + [False]
    np.testing.assert_array_equal(batch["vlm.strategy_embedding"][2].numpy(), expected_embedding(keys[2], DIM))
    assert batch["frame_idx"].tolist() == frames * 2


def test_with_annotations_callable_and_item_key(store_path):
    # index 2 comes back as sample 5 (a filtered frame replaced by another): by index the annotation
    # would be tok0002's; item_key_fn makes it follow the returned sample.
    base = VADLikeDataset(KEYS[:8], substitute={2: 5})
    by_index = WithAnnotations(base, store_path, lambda i: base.data_infos[i]["token"])
    assert by_index[2]["realad_key"] == KEYS[2]
    by_item = WithAnnotations(base, store_path, "nuscenes", item_key_fn=sample_idx_of)
    assert by_item[2]["realad_key"] == KEYS[5] and by_item[2]["sample_idx"] == KEYS[5]
    np.testing.assert_array_equal(by_item[2]["realad_strategy_embedding"].numpy(), expected_embedding(KEYS[5], DIM))
    out = list(DataLoader(by_item, batch_size=4, num_workers=2, multiprocessing_context="fork", collate_fn=collate, timeout=120))
    assert out[0]["realad_key"][2] == KEYS[5]


def test_with_annotations_item_key_outside_keys(store_path):
    base = VADLikeDataset(KEYS[:4])
    base.data_infos[3] = dict(base.data_infos[3], token="ghost")  # returned item's key was never loaded
    ds = WithAnnotations(base, store_path, lambda i: KEYS[i], item_key_fn=sample_idx_of)
    with pytest.raises(MissingKeysError, match="ghost"):
        ds[3]
    masked = WithAnnotations(base, store_path, lambda i: KEYS[i], item_key_fn=sample_idx_of, missing="mask")
    assert not bool(masked[3]["realad_present"]) and masked[3]["realad_key"] == "ghost"
    assert masked[3]["realad_command_index"].tolist() == [-1] * 4


def test_with_annotations_errors(store_path):
    class Tuples(Dataset):
        data_infos = [{"token": KEYS[0]}]

        def __len__(self):
            return 1

        def __getitem__(self, i):
            return (torch.zeros(1), 0)

    with pytest.raises(TypeError, match="dict items"):
        WithAnnotations(Tuples(), store_path, "nuscenes")[0]
    once = WithAnnotations(VADLikeDataset(KEYS[:2]), store_path, lambda i: KEYS[i])
    with pytest.raises(KeyError, match="another prefix"):
        WithAnnotations(once, store_path, lambda i: KEYS[i])[0]
    with pytest.raises(ValueError, match="one of"):
        WithAnnotations(VADLikeDataset(KEYS[:2]), store_path, "waymo")
    with pytest.raises(TypeError, match="data_infos"):
        WithAnnotations(AnnotationDataset(store_path, KEYS[:2]), store_path, "nuscenes")


def test_collate_lists_what_it_cannot_stack():
    batch = collate([{"a": torch.ones(2), "b": torch.ones(1), "c": "x"}, {"a": torch.zeros(2), "b": torch.ones(3), "c": "y"}])
    assert batch["a"].shape == (2, 2) and isinstance(batch["b"], list) and batch["c"] == ["x", "y"]
    assert collate([]) == {}
