# Two intersections, each with its RSU and a vehicle driving through it; one router.
# Needs demo_out/data (made by `make demo`) or --data DIR; override the port with --port.
# Every vehicle hears every RSU of the region and fuses only the one whose grid it is in.
name: multi-rsu
data: demo_out/data
checkpoint: checkpoints/tiny-vi.pt
region: demo
port: 7447
start_delay_s: 15
rsus:
  - sequence: int000_d000
    link: dsrc-6mbps
    codec: {quant: int8, compression: zstd}
  - sequence: int001_d000
    link: cv2x
    codec: {quant: fp16, compression: zstd}
vehicles:
  - sequence: int000_d000
    sync: sync
  - sequence: int001_d000
    sync: async
