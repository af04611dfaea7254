accelerator: cpu
devices: 1
strategy: auto
precision: 32-true   # auto: bf16 mixed where this CPU runs it faster (mmar/autoprecision.py)
