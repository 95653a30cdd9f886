hidden: [128]               # DEVIATION (quick scale): width 128 instead of the preset's 512 (1,331 candidates
                            # per step cost ~15 ms at 512 on this CPU); null: the maniskill preset
last_k: 5
negative_keep: 0.2
fit:
  epochs: 60
  batch_size: 256
  lr: 1.0e-3
  optimizer: adam
  class_balanced: true
  val_fraction: 0.2
