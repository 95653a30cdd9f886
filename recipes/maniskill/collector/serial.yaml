backend: local              # local: torchrl.collectors.Collector over a SerialEnv; ray: collector=ray
num_envs: 2
frames_per_batch: 320
