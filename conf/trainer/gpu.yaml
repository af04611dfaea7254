# One GPU, mixed precision (the release trained the generator and refiner in fp16; the tokenizer
# stays in fp32 through its own tokenizer.fit.precision, as released).
accelerator: gpu
devices: 1
strategy: auto
precision: 16-mixed
