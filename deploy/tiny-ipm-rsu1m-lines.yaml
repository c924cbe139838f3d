# Sixth training stage (checkpoints/README.md): the stage-3 configuration plus an auxiliary
# per-class line head on the decompressed RSU BEV, supervised over the whole 90 x 90 m RSU grid
# (loss.rsu_lines), and bf16 convolutions (train.precision) for 1.6x the steps per hour on
# this CPU's AMX units.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
train: {precision: bf16}
