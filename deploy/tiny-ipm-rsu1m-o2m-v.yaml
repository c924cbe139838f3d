# The one-to-many fine-tune's vehicle-only configuration: tiny-ipm-rsu1m-detail-v.yaml (the
# shipped tiny-v's) with the same training-only group as tiny-ipm-rsu1m-o2m.yaml.
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
ground_detail: {width: 32, oversample: 2}
loss: {one_to_many: {instances: 90, repeats: 3}}
train: {precision: bf16}
