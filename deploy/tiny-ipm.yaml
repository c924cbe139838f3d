# Model overrides used for the shipped tiny checkpoints (checkpoints/README.md): IPM instead of
# GKT, and neither the RSU relevance loss nor sparsified-message training, which came later
# (deploy/tiny-ipm-dense.yaml has them).
view_transform: {kind: ipm}
loss: {rsu_relevance: 0.0}
train: {rsu_sparse_prob: 0.0}
