# @package _global_
# The authors' setting, for a GPU: ResNet-50 (ImageNet weights, downloaded by torchvision) cut
# at layer3 on the full 110x200 frame (1024x7x13), the policy's 256-wide convs, critic 10-20
# steps (120 - 20 i early) and posterior 50 steps of 500, 10 trajectories per iteration, BC
# 5000 epochs at lr 1e-4 (REFERENCE.md).
profile_name: faithful
device: auto
env:
  features:
    arch: resnet50
    layer: layer3
    weights: imagenet
    resize: null
model:
  conv_channels: [256, 256]
trainer:
  iterations: 500
  bc_epochs: 5000
  bc_lr: 1.0e-4
