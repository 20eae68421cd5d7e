"""``python -m drifteval.cli``: the ``drifteval`` command."""

from drifteval.cli import main

main()
