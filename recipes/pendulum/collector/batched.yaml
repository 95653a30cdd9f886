backend: local              # one natively batched env: num_envs pendulums in one tensor op per step
num_envs: 100
frames_per_batch: 4000
action_noise: 0.0           # std of additive Gaussian action noise on collection (x the half-range; 0: the actor's own sampling only)
