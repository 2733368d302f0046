"""Benchmarks. Run each from the repo root as a module, e.g. ``python -m bench.annotate``
(as ``python bench/annotate.py`` a script named like a package would shadow that package).
Each reports ratios against a baseline measured in the same run."""
