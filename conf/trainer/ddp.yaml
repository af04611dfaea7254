# Every visible GPU, data parallel. Metrics sync across processes (per-sequence states).
accelerator: gpu
devices: -1
strategy: ddp
precision: 16-mixed
num_workers_per_loader: null
