# Every visible GPU, data parallel. Metrics sync across processes (per-sequence states).
accelerator: gpu
devices: -1
strategy: ddp
precision: 16-mixed
