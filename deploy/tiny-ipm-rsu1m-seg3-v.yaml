# The line-head fine-tune's vehicle-only configuration: tiny-ipm-rsu1m-seg3.yaml without the RSU
# line head (a vehicle-only model never sees an RSU message to train it on).
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
ground_detail: {width: 32, oversample: 2}
loss: {seg: 3.0}
train: {precision: bf16}
