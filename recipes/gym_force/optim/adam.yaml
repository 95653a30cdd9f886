lr: 3.0e-4
steps: 300                  # gradient steps per round
batch_size: 256
