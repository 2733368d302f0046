"""The ``realad`` command line: one module per command family, assembled by :mod:`annotate.cli.main`.

- :mod:`annotate.cli.annotate`: ``annotate``, ``prompts``;
- :mod:`annotate.cli.store`: ``query``, ``show``, ``stats``, ``export``, ``store compact``, ``store verify``;
- :mod:`annotate.cli.embed`: ``embed``, ``search``, ``store add-reference``, ``store add-reviews``;
- :mod:`annotate.cli.frames`: ``frames``;
- :mod:`annotate.cli.reference`: ``reference``;
- :mod:`annotate.cli.evaluate`: ``eval``;
- :mod:`annotate.cli.report`: ``report``;
- :mod:`annotate.cli.demo`: ``demo``;
- :mod:`annotate.cli.common`: what they share (options, store opening, table formatting, errors);
- :mod:`annotate.cli.fields`: options built from the config dataclasses' fields.

``from annotate.cli import app, main`` gives the assembled app (as before the package existed).
"""
from annotate.cli.main import app, main

__all__ = ["app", "main"]
