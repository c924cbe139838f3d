# Overrides for the last training stage of the shipped tiny checkpoints (checkpoints/README.md):
# IPM as before, and a 5x stronger dense BEV line loss. At weight 1 the fused BEV barely told a
# divider cell from its neighbours (sigmoid 0.17 on vs 0.13 off) after 3200 steps.
view_transform: {kind: ipm}
loss: {seg: 5.0}
