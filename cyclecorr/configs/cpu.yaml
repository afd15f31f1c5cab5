# Short CPU runs: EfficientNet-Lite0 with the offline ImageNet weights, small images, and a larger
# learning rate (docs/method.md, Pitfalls: the paper's 3e-5 barely moves short CPU runs).
model: {backbone: efficientnet_lite0, dim: 64, pretrained: true}
data: {size: [240, 320], num_workers: 1}
optim: {lr: 3.0e-4}
trainer: {batch_size: 4, batches_per_epoch: 200, epochs: 1, checkpoint_every: 100, log_every: 5, channels_last: true}
# validation every 25 steps (at most 9 candidates in a 200-step epoch, each a few seconds on a CPU)
validation: {every: 25}
