# One CSV file per stage under the job's output folder.
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
