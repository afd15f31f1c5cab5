"""Pictures of what a model does: matching heatmaps, PCA descriptor images, confidence maps."""
