backend: local              # local: torchrl.collectors.Collector over a SerialEnv; ray: collector=ray
num_envs: 8
frames_per_batch: 1600
