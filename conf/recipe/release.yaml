# @package _global_
# The released code's settings (the default): they produced the paper's numbers. Every value of
# conf/train.yaml, conf/model/motionmar.yaml and conf/experiment/paper_s* is the release's; the
# places where the paper states something else are collected in conf/recipe/paper.yaml.
meta:
  recipe: release
