# One RSU and one vehicle on the same drive, through one router on loopback.
# Needs demo_out/data (made by `make demo`) or --data DIR; override the port with --port.
# Every RSU and vehicle entry may also set its process's compute: threads (torch threads,
# default 1) and precision (fp32 or bf16, default fp32). An RSU's average_frames: K sends the
# mean of its last K messages (shared/rsu_average.py; default 1, the paper's single frame), and
# its heartbeat_s the period of its status heartbeat (default 1). A vehicle's memory: DECAY turns
# on the map memory (shared/map_memory.py), with memory_confirm and memory_fuse as v2i vehicle's.
name: one-intersection
data: demo_out/data
checkpoint: checkpoints/tiny-vi.pt
region: demo
port: 7447
start_delay_s: 10
rsus:
  - sequence: int000_d000
    link: dsrc-6mbps
    codec: {quant: int8, compression: zstd}
    threads: 1
vehicles:
  - sequence: int000_d000
    sync: sync
