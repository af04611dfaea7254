# One GPU, mixed precision (the release trained the generator and refiner in fp16).
accelerator: gpu
devices: 1
strategy: auto
precision: 16-mixed
num_workers_per_loader: null
