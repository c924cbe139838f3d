# Drives that start 0-30 m before the stop line instead of 10-45 m (the tiny preset's): of a drive's
# 8 frames more are in and past the intersection, where the shipped files scored 2.8 mAP (the
# intersection centre within 8 m of the ego) against 29.8 on the approach (benchmarks/bench_gap).
ego_start_m: [0, 30]
