# Seventh training stage (checkpoints/README.md): the sixth's configuration (RSU line head, bf16)
# plus the ground detail on both sides: the normalized pixels sampled on a ground grid twice as
# fine as each BEV (0.25 m ego, 0.5 m RSU) and brought down to its cells by a small CNN, added to
# the IPM BEV, so a marking's place inside a cell is not lost at the backbone's stride 8.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
train: {precision: bf16}
