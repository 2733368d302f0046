"""Annotation side of realad: answer validation, dataset sources, VLM backends and the engine."""
