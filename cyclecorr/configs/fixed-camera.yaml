# Fixed-camera recordings (a static background fills most of every frame; docs/foreground.md).
# Layer it over a base preset and give the foreground masks:
#   cyclecorr train --config cpu --config fixed-camera --masks frames/masks ...
# Each value is measured in benchmarks/README.md, sections static_*_rot180*.
sampling: {foreground_fraction: 0.8}
# New backgrounds for A^ and B: position in the static scene stops being a way to close the cycle.
# background.foreground_cycle stays off: it measured slightly worse (docs/foreground.md).
background: {randomize: 0.5, replacement: textures}
# Objects turn freely on the table between frames (in-plane for a top-down camera); the default
# 30 degrees left the trained models below their ImageNet start on the static benchmark.
augment: {affine: {degrees: 180}}
# Start from the ImageNet features (PCA head) and keep their BatchNorm statistics.
model: {head_init: pca, freeze_batchnorm: true}
