domain: go2                 # the paper's Go2 settings (Go2TerrainConfig defaults)
parallel: true
terrain:
  max_steps: 40
  bump_mode: replace
baseline: baseline.pt
actor_hidden: [512, 256, 128]
