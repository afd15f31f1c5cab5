"""cyclecorr: dense view-invariant descriptors from unordered RGB images (Cycle-Correspondence Loss)."""

__version__ = "0.1.0"
