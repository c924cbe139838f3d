# Twelfth training stage (checkpoints/README.md): the seventh's configuration with quality
# targets for the class scores: a matched query learns exp(-d / 1 m), d its mean point distance
# to its GT, instead of 1 (GFL's quality focal loss). Chamfer AP ranks by score, so the score
# should say how well an element is placed, not only that it exists.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
loss: {quality_m: 1.0}
train: {precision: bf16}
