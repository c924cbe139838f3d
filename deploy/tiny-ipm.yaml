# Model overrides used for the shipped tiny checkpoints: IPM instead of GKT (see checkpoints/README.md).
view_transform: {kind: ipm}
