"""Training: config defaults, the Lightning module, and the run builder."""
