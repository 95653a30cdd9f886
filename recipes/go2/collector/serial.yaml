backend: local              # local: torchrl.collectors.Collector over a SerialEnv/ParallelEnv; ray: RayCollector
num_envs: 4
frames_per_batch: 800
