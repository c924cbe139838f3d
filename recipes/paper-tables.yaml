# The rows of the paper's Tables 2, 3 and 4 on the synthetic benchmark, each trained from scratch
# at one equal budget: `v2i recipe recipes/paper-tables.yaml --out runs/paper-tables` (resumable),
# then scored, timed and sized by `python -m benchmarks.bench_tables` (make bench runs both).
#
# The budget is 150 steps of batch 4 (600 samples, 0.375 of an epoch of the tiny train split),
# the tiny preset's schedule shortened to it: what 2 CPU cores train in about half an hour for all
# six rows. It ranks the variants at the start of training; it is not the paper's accuracy, which
# needs a GPU and the paper-size presets (set `preset: paper-r18` and larger `steps` there).

preset: tiny

datasets:
  # the same dataset as the benchmarks' data/tiny (seed 0): its val split, 8 intersections no
  # row trains on, scores every row
  tiny: {seed: 0}

# the tiny preset (R18, GKT view transform, decoupled self-attention), changed by these
configs:
  decoupled: {}
  vanilla: {network: {decoder: {self_attn: vanilla}}}
  r50: {network: {backbone: {name: resnet50}}}
  ipm: {network: {view_transform: {kind: ipm}}}
  lss: {network: {view_transform: {kind: lss}}}

# no heads are fitted and nothing is shipped: each row is its network as trained
networks:
  # Table 2 (and 3: vanilla against decoupled; and 4: the GKT row)
  v-r18-decoupled:
    mode: v
    stages: [{name: "1", data: tiny, config: decoupled, epochs: 1, steps: 150}]
  vi-r18-vanilla:
    mode: vi
    stages: [{name: "1", data: tiny, config: vanilla, epochs: 1, steps: 150}]
  vi-r18-decoupled:
    mode: vi
    stages: [{name: "1", data: tiny, config: decoupled, epochs: 1, steps: 150}]
  vi-r50-decoupled:
    mode: vi
    stages: [{name: "1", data: tiny, config: r50, epochs: 1, steps: 150}]
  # Table 4: the BEV extractors (GKT is vi-r18-decoupled)
  vi-r18-ipm:
    mode: vi
    stages: [{name: "1", data: tiny, config: ipm, epochs: 1, steps: 150}]
  vi-r18-lss:
    mode: vi
    stages: [{name: "1", data: tiny, config: lss, epochs: 1, steps: 150}]
