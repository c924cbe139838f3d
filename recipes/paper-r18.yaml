# The paper's V&I network with ResNet-18 (the paper-r18 preset: 256 channels, MapTR's decoder
# sizes, 1920 x 1080 cameras) on the paper-scale synthetic dataset (10669 train / 4585 val
# samples, 1920 x 1080 images), trained from scratch as the paper trains it:
#
#   v2i recipe recipes/paper-r18.yaml --out runs/paper-r18          # one GPU (resumable)
#
# On several GPUs, generate the dataset once with this recipe (or `v2i dataset generate
# runs/paper-r18/data/paper --preset paper --seed 0`) and train the stage under torchrun with
# the same settings (README, "Training on several GPUs"): the global batch below stays the
# batch whatever the number of processes, so the run is the same run.
#
# The paper: AdamW, lr 2e-4 at one sample a step (backbone x0.1), weight decay 1e-4, steps at
# 70% and 90% of 30 epochs (110 for its best figures); here the global batch is 8 and the lr
# follows it by the square-root rule (2e-4 x sqrt(8) = 5.7e-4). bf16 autocast where the GPU runs
# it natively (fp32 on a CPU without it). About 40,000 steps: GPU time, not this machine's.

preset: paper-r18

datasets:
  paper: {preset: paper, seed: 0}

configs:
  paper:
    train: {batch_size: 8, lr: 2.0e-4, lr_batch: 1, backbone_lr_mult: 0.1, warmup_steps: 500, precision: bf16, workers: 8}

networks:
  vi-r18:
    mode: vi-dropout
    stages: [{name: "1", data: paper, config: paper, epochs: 30}]
