hidden: null                # the domain's preset: [theta, omega, time_left, push, weakness] -> 64 -> 64
last_k: 5                   # finetuning labels: the last 5 steps of a failed episode positive
negative_keep: 1.0          # no downsampling (episodes are 40 steps)
fit:
  epochs: 60
  batch_size: 256
  lr: 3.0e-3
  optimizer: adam
  class_balanced: true
  val_fraction: 0.2
