# One RSU and one vehicle on the same drive, through one router on loopback.
# Needs demo_out/data (made by `make demo`) or --data DIR; override the port with --port.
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
vehicles:
  - sequence: int000_d000
    sync: sync
