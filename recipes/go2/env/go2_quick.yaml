domain: go2                 # torchrl_crit.domains.go2.Go2Domain (Go2TerrainEnv under GymWrapper)
parallel: false             # true: ParallelEnv workers (see benchmarks/go2.py for the 2-core numbers)
terrain:                    # overrides of Go2TerrainConfig (defaults = the paper's settings)
  max_steps: 40             # success: destination (1.5 m ahead) reached within 40 policy steps
  bump_mode: replace        # the terrain holds the current step's bump (see go2_terrain.py)
baseline: baseline.pt       # relative to this recipe folder (trained by train_baseline.py)
actor_hidden: [512, 256, 128]
