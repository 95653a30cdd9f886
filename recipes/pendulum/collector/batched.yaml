backend: local              # one natively batched env: num_envs pendulums in one tensor op per step
num_envs: 100
frames_per_batch: 4000
