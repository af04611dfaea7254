# @package _global_
# S3 at the published sizes: 14 AMASS subsets (11753 / 1307), three trackers. The release's S3
# tokenizer is larger (codebook 2048 x 256, 6 + 6 layers), trained at lr 3e-4 for 100 epochs;
# decoding tau 1.0; the MRN losses use the S2/S3 weights.
defaults:
  - paper_s2
  - override /data: amass_s3
  - _self_
meta:
  experiment: paper_s3
tokenizer:
  model:
    codebook_size: 2048
    code_dim: 256
    enc_layers: 6
    dec_layers: 6
  optim:
    lr: 3.0e-4
