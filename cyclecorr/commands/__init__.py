"""Sub-commands of the ``cyclecorr`` CLI (argument parsing only)."""

# Help text of every argument that takes a model (cyclecorr.models.load_any resolves them). Kept
# here, not imported from cyclecorr.models, so that ``cyclecorr --help`` does not import torch.
MODEL_HELP = "model.safetensors, a training run folder (holding model.safetensors), or a training .ckpt"
