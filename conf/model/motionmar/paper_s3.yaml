# @package _global_
# MotionMAR on S3 as released: a larger tokenizer (codebook 2048 x 256, 6 + 6 layers) at lr 3e-4
# for 100 epochs; decoding tau 1.0 and the S2/S3 MRN weights as on S2.
defaults:
  - paper_s2
tokenizer:
  model:
    codebook_size: 2048
    code_dim: 256
    enc_layers: 6
    dec_layers: 6
  optim:
    lr: 3.0e-4
