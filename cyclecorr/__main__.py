"""``python -m cyclecorr ...``: the ``cyclecorr`` command (for environments without its script)."""

from cyclecorr.cli import main

raise SystemExit(main())
