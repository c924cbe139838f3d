# A fine-tune that weighs the BEV line head three times as much (loss.seg 3): the scores read
# that head (decoder.seg_rescore), so a sharper line head should rank the elements better.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
loss: {seg: 3.0}
train: {precision: bf16}
