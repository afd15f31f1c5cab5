"""Sub-commands of the ``cyclecorr`` CLI (argument parsing only)."""
