# Data parallel on CPU processes (gloo): what the tests run, and a CPU cluster node. Each process
# takes its share of every global batch (fit.batch_size), so the steps are one process's.
accelerator: cpu
devices: 2
strategy: ddp
precision: 32-true
