backend: local              # local: torchrl.collectors.Collector over a SerialEnv
num_envs: 8
frames_per_batch: 1600
