"""``python -m dip_core.cli``: the ``dip-rl`` command."""

from dip_core.cli import main

raise SystemExit(main())
