# The line-head fine-tune again with the BEV line loss weighted 5 (loss.seg 5): a stronger pull of
# the shared BEV features toward the paint than the 3 that stage 11 trained with.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
loss: {seg: 5.0}
train: {precision: bf16}
