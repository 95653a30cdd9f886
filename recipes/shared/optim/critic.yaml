# for loss=failure_critic_bc: the critic is fitted alone first (fitted Q iteration needs >= horizon target updates)
lr: 1.0e-3
steps: 5000                 # gradient steps per round
critic_warmup: 3000         # the first 3000 train only the critic (60 hard target updates at interval 50)
batch_size: 256
