lr: 1.0e-3
steps: 1000                 # gradient steps per round
batch_size: 256
