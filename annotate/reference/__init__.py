"""Reference commands: what the recorded ego motion says the ego did next, per frame.

A planner trains on the VLM's commands; the dataset records what the car actually did. This
package turns that record into the four tactical commands, so that ``realad eval`` can score an
annotation set without training a planner:

- :mod:`annotate.reference.rules`: the rules, their constants and units (:class:`Rules`, every
  constant overridable with ``realad reference --set-constant NAME=VALUE``), the output
  :data:`SCHEMA`, the datasets they apply to;
- :mod:`annotate.reference.datasets`: the measured quantities of each nuScenes sample and
  Bench2Drive frame, through the rules (:func:`compute_reference`);
- :mod:`annotate.reference.fileformat`: the reference's Parquet and JSON-lines files, the rules
  recorded with them (:func:`write_reference`, :func:`load_reference`).
"""
from annotate.reference.datasets import bench2drive_rows, compute_reference, nuscenes_rows, quaternion_matrix
from annotate.reference.fileformat import (
    FORMAT,
    HEADER_KEY,
    METADATA_KEY,
    file_kind,
    jsonl_lines,
    load_reference,
    make_table,
    reference_info,
    summary_counts,
    write_reference,
)
from annotate.reference.rules import (
    DATASETS,
    DECEL_STEP_S,
    MEASURED,
    ROAD_OPTIONS,
    SCHEMA,
    ReferenceDataError,
    Rules,
    direction_from_offset,
    emergency_command,
    road_option_commands,
    speed_command,
    speed_profile_figures,
)

__all__ = [
    "DATASETS", "DECEL_STEP_S", "FORMAT", "HEADER_KEY", "MEASURED", "METADATA_KEY", "ROAD_OPTIONS", "SCHEMA",
    "ReferenceDataError", "Rules", "bench2drive_rows", "compute_reference", "direction_from_offset",
    "emergency_command", "file_kind", "jsonl_lines", "load_reference", "make_table", "nuscenes_rows",
    "quaternion_matrix", "reference_info", "road_option_commands", "speed_command", "speed_profile_figures",
    "summary_counts", "write_reference",
]
