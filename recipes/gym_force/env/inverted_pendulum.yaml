env_id: InvertedPendulum-v5
body: pole                  # the pushed body
horizon: 50                 # policy steps; reaching it is a success
baseline: baseline.pt       # relative to this recipe folder (trained by train_baseline.py)
actor_hidden: [64, 64]
