# @package _global_
# The default: the whole pipeline on the embedded synthetic set with tiny models, on 2 CPU cores in
# minutes. The sizes are the family's: conf/model/motionmar/quickstart.yaml, conf/model/sage/...
meta:
  experiment: quickstart
