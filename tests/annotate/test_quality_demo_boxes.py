"""The demo writes a sample_annotation (instance, category, visibility) for every object it draws, where it
drew it, so grounding on the demo is measured against what the images show."""
from __future__ import annotations

import json
from collections import Counter

from annotate.demo import scenes
from annotate.demo.run import GROUND_TRUTH_FILE, write_demo_dataset
from annotate.quality.grounding import detection_class, nuscenes_boxes


def test_every_drawn_object_has_a_box_in_view_where_it_was_drawn(tmp_path):
    root = tmp_path / "nuscenes"
    tokens = write_demo_dataset(root, 16)
    truth = json.loads((root / GROUND_TRUTH_FILE).read_text())
    tables = {name: json.loads((root / "v1.0-mini" / f"{name}.json").read_text())
              for name in ("sample_annotation", "instance", "category", "visibility")}
    category = {c["token"]: c["name"] for c in tables["category"]}
    instance = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
    visibilities = {v["token"] for v in tables["visibility"]}
    boxes = nuscenes_boxes(root).table.to_pylist()
    drawn_total = 0
    for tok in tokens:
        drawn = scenes.generate_scene(truth[tok]["seed"]).objects
        drawn_total += len(drawn)
        anns = [a for a in tables["sample_annotation"] if a["sample_token"] == tok]
        assert Counter(instance[a["instance_token"]] for a in anns) == Counter(o.category for o in drawn)
        assert all(a["visibility_token"] in visibilities for a in anns)
        mine = [b for b in boxes if b["key"] == tok]
        assert Counter(b["cls"] for b in mine) == Counter(detection_class(o.category) for o in drawn)
        assert all(b["in_frustum"] for b in mine)  # drawn in the image: projects into it
        for o in drawn:  # where the renderer's camera saw it (plus the camera's mounting offset)
            assert any(abs(b["ahead_m"] - (o.ahead_m + 1.70)) < 0.2 and abs(b["left_m"] + o.right_m - 0.016) < 0.2
                       for b in mine)
    assert drawn_total > 0
    # no object is written that was not drawn (the layout's default car is not there)
    assert len(tables["sample_annotation"]) == drawn_total
