backend: local              # local: torchrl.collectors.Collector over a SerialEnv; ray: collector=ray
num_envs: 2
frames_per_batch: 320
action_noise: 0.0           # std of additive Gaussian action noise on collection (x the half-range; 0: the actor's own sampling only)
