accelerator: cpu
devices: 1
strategy: auto
precision: 32-true
num_workers_per_loader: null   # null: data.num_workers
