# The third stage tried on the stage-2 tiny checkpoints and not shipped (checkpoints/README.md):
# IPM as before, and a 5x stronger dense BEV line loss. At weight 1 the fused BEV barely told a
# divider cell from its neighbours (sigmoid 0.17 on vs 0.13 off) after 3200 steps. No BEV
# encoder (it came later).
view_transform: {kind: ipm}
bev_encoder: {blocks: 0}
loss: {seg: 5.0}
