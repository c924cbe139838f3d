# A fine-tune with one-to-many matching (loss.one_to_many; H-DETR's hybrid matching, as MapTRv2
# trains): 90 training-only queries, matched to every GT element repeated 3 times, beside the 30
# the model keeps. In the intersection the decoder places almost nothing (docs/RESULTS.md); each
# GT there then teaches four queries per step instead of one. Otherwise the stage-11 recipe.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_line_head: true
ground_detail: {width: 32, oversample: 2}
loss: {seg: 3.0, one_to_many: {instances: 90, repeats: 3}}
train: {precision: bf16}
