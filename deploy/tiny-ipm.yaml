# Model overrides of the first two training stages of the shipped tiny checkpoints
# (checkpoints/README.md): IPM instead of GKT, and neither the BEV encoder, nor the RSU
# relevance loss, nor sparsified-message training, which all came later
# (deploy/tiny-ipm-rsu1m.yaml is the stage that adds them).
view_transform: {kind: ipm}
bev_encoder: {blocks: 0}
loss: {rsu_relevance: 0.0}
train: {rsu_sparse_prob: 0.0}
