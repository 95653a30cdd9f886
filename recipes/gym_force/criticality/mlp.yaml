hidden: [64, 64]            # [obs, force] -> 64 -> 64 -> 2 (a small Go2-style MLP)
last_k: 5                   # failed episodes: last 5 steps positive
negative_keep: 0.2          # negative downsampling (the paper's Go2 rule keeps 1:100 of much longer runs)
fit:
  epochs: 60
  batch_size: 256
  lr: 1.0e-3
  optimizer: adam
  class_balanced: true
  val_fraction: 0.2
