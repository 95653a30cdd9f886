# A one-minute smoke version of paper.yaml (fewer seeds and epochs; same geometry).
seeds: 3
epochs: 150
eval_every: 10
