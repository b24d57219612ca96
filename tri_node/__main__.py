"""Entry point for ``python -m tri_node``: the same command line as the ``tri_node`` script."""

from tri_node.cli import main

raise SystemExit(main())
