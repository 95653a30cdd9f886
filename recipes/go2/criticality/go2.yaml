hidden: null                # null: the go2 preset, 56 -> 256 -> 256 -> 2, ReLU
last_k: 4                   # failed episodes: last 4 steps positive (early failures truncated first)
negative_keep: 0.1          # DEVIATION (quick scale): 1:10; the paper's 1:100 leaves ~180 negatives of 600 episodes
fit:
  epochs: 100               # the paper: 100 epochs, CrossEntropy, Adam 1e-3, batch 512
  batch_size: 512
  lr: 1.0e-3
  optimizer: adam
  class_balanced: false
  val_fraction: 0.2
