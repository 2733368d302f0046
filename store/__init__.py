"""Feature store of annotations: atomic Parquet shards, DuckDB reader, dataloader, memory buffer."""
