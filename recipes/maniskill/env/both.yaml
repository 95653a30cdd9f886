domain: maniskill
tasks: [StackCube-v1, PegInsertionSide-v1]
one_hot_tasks: [StackCube-v1, PegInsertionSide-v1]
horizon: null               # each task's registered max_episode_steps (50 / 100)
sim_backend: cpu
baseline: baseline.pt
actor_hidden: [256, 256]
