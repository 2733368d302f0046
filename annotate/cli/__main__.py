"""``python -m annotate.cli``: the ``realad`` command."""
from annotate.cli.main import main

main()
