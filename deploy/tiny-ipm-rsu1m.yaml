# Third training stage of the shipped tiny checkpoints (checkpoints/README.md): IPM, a BEV
# encoder after fusion (the preset's), the RSU grid refined from 1.5 m to 1.0 m cells so that
# crossings and stop lines can be placed to a metre, the RSU relevance loss and
# sparsified-message training (the defaults).
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
