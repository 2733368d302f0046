"""The data contract: every writer and reader of annotations imports from here.

- :mod:`schemas.commands` fixes the command vocabulary and the one-hot layout.
- :mod:`schemas.annotation` fixes the Arrow schema of one stored annotation row.
"""
from schemas.annotation import (
    COLUMN_NAMES,
    COLUMNS,
    IMAGE_POLICIES,
    META_EMBEDDING_DIM,
    META_ENCODER_ID,
    META_SCHEMA_VERSION,
    SCHEMA_VERSION,
    SET_COLUMNS,
    Column,
    annotation_schema,
    annotation_set_id,
    rows_to_table,
    schema_embedding_dim,
    set_identity,
    unicode_problem,
)
from schemas.commands import (
    ALL_COMBINATIONS,
    CATEGORIES,
    LABEL_ALIASES,
    LABELS,
    ONEHOT_SIZE,
    ONEHOT_SLOTS,
    OPTIONS,
    PROB_OPTIONS,
    PROB_SIZE,
    PROB_SLOTS,
    choice_indices,
    choices_from_onehot,
    format_command,
    onehot,
    probs_to_choices,
    probs_vector,
)

__all__ = [name for name in dir() if not name.startswith("_")]
