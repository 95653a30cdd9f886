backend: ray                # torchrl.collectors.distributed.RayCollector (pip install 'torchrl-crit[ray]')
num_envs: 2                 # sub-envs per remote collector
frames_per_batch: 400       # per remote collector
action_noise: 0.0           # std of additive Gaussian action noise on collection (x the half-range; 0: the actor's own sampling only)
ray:
  num_collectors: 2         # remote collectors (one worker process each); raise on a cluster
  init_config:              # ray.init(**init_config) unless Ray already runs; address: auto joins a cluster
    num_cpus: 2
    include_dashboard: false
  remote_config:            # resources per remote collector
    num_cpus: 1
    num_gpus: 0
    memory: 1073741824
