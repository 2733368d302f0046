"""The data contract: every writer and reader of annotations imports from here.

- :mod:`schemas.commands` fixes the command vocabulary and the one-hot layout.
- :mod:`schemas.annotation` fixes the Arrow schema of one stored annotation row.
"""
from schemas.commands import (
    CATEGORIES,
    OPTIONS,
    PROB_OPTIONS,
    LABELS,
    LABEL_ALIASES,
    ONEHOT_SLOTS,
    ONEHOT_SIZE,
    PROB_SLOTS,
    PROB_SIZE,
    ALL_COMBINATIONS,
    onehot,
    choices_from_onehot,
    choice_indices,
    format_command,
    probs_vector,
    probs_to_choices,
)
from schemas.annotation import (
    SCHEMA_VERSION,
    COLUMNS,
    annotation_schema,
    annotation_set_id,
    set_identity,
    SET_COLUMNS,
    rows_to_table,
    COLUMN_NAMES,
    Column,
    schema_embedding_dim,
    META_SCHEMA_VERSION,
    META_EMBEDDING_DIM,
    META_ENCODER_ID,
)

__all__ = [name for name in dir() if not name.startswith("_")]
