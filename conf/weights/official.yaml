# @package _global_
# The release's published weights, imported once with
#   mmar import-official <release outputs/ folder> --setting s1|s2|s3
# Nothing is trained: the job evaluates the imported stages with the published protocol and writes
# a record that `mmar tables` puts under the paper's MotionMAR row. The networks are fixed by the
# files, so the config must describe them (experiment=paper_s1|s2|s3; the job checks every field).
weights:
  source: official
  setting: null    # s1 | s2 | s3; null: from the data (amass_s1 -> s1, amass_s2 -> s2, amass_s3 -> s3)
meta:
  model: motionmar_official
