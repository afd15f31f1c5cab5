# The paper's settings: ResNet-50 (output stride 8), 16-bit mixed precision on GPU, AdamW 3e-5.
model: {backbone: resnet50, dim: 64, pretrained: true}
data: {size: [480, 640]}
optim: {lr: 3.0e-5}
trainer: {batch_size: 4, batches_per_epoch: 2000, precision: auto}
