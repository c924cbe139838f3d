# The stage-11 recipe with the RSU line head's loss weighted 3 (loss.rsu_lines 3): the RSU's own
# BEV localizes crossings better than the fused one (bench_bev_seg: 0.39 probability on their
# cells against 0.21 beside them; fused 0.29 against 0.24), so a sharper RSU BEV is what the
# fused one can inherit, as weighting the fused line loss 3 sharpened the decoder's input.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
loss: {seg: 3.0, rsu_lines: 3.0}
train: {precision: bf16}
