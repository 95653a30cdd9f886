lr: 1.0e-3
steps: 5000                 # gradient steps per round
critic_warmup: 3000         # the first 3000 fit only the critic (60 target updates: beyond the 40-step horizon)
batch_size: 256
