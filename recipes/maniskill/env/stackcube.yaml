domain: maniskill
tasks: [StackCube-v1]       # the tasks this run rolls out (sub-env i runs tasks[i % len])
one_hot_tasks: [StackCube-v1, PegInsertionSide-v1]  # the multi-task policy's task one-hot (fixed order)
horizon: 80                 # DEVIATION: ManiSkill registers 50; the scripted expert needs ~40-50 steps
sim_backend: cpu            # gpu: ManiSkill's GPU sim (many parallel envs) on a CUDA machine
baseline: baseline.pt       # relative to this recipe folder (StackCube only; command in train_baseline.py's docstring)
actor_hidden: [256, 256]
