# The RSU cameras at twice the tiny input (512 x 288 instead of 256 x 144), everything else as
# deploy/tiny-ipm-rsu1m.yaml: one feature cell then spans about half as many metres across a
# crossing or a stop line (bench_resolution). Data: RSU images rendered at 512 x 288
# (deploy/dataset-rsu512.yaml).
view_transform: {kind: ipm}
rsu_bev: {front: 45, rear: 45, left: 45, right: 45, resolution: 1.0}
rsu_image_size: [288, 512]
