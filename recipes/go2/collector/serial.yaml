backend: local              # local: torchrl.collectors.Collector over a SerialEnv/ParallelEnv; ray: RayCollector
num_envs: 4
frames_per_batch: 800
action_noise: 0.0           # std of additive Gaussian action noise on collection (x the half-range; 0: the actor's own sampling only)
