# The shipped tiny configuration (deploy/tiny-ipm.yaml) with stride-4 image features: ResNet
# layer1 joins the FPN, so the 144x256 front image gives a 36x64 map instead of 18x32.
view_transform: {kind: ipm}
backbone: {stages: [layer1, layer2, layer3]}
bev_encoder: {blocks: 0}
loss: {rsu_relevance: 0.0}
train: {rsu_sparse_prob: 0.0}
