# One RSU and one vehicle on the same drive, through one router on loopback.
# Needs demo_out/data (made by `make demo`) or --data DIR; override the port with --port.
# Every RSU and vehicle entry may also set its process's compute: threads (torch threads,
# default 1) and precision (fp32 or bf16, default fp32); an RSU's heartbeat_s is the period of
# its status heartbeat (default 1). profile: full runs every stage after the network on the
# vehicles, the map memory included (default: the fast default profile; v2i launch --profile).
# Keys are made per run and every RSU message is signed (signed: false for an unsigned testbed);
# tls: true runs every link over mutual TLS with certificates made per run (deploy/zenoh/tls/).
# Faults to inject per RSU: link_loss (per fragment, instead of the profile's) and blackout
# ([start_s, duration_s] of the drive with no link).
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
