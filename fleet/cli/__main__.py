"""``python -m fleet.cli``: the same as the ``fleet`` script."""

from fleet.cli.app import main

main()
