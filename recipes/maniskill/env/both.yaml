domain: maniskill
tasks: [StackCube-v1, PegInsertionSide-v1]  # sub-env i runs tasks[i % len]
one_hot_tasks: [StackCube-v1, PegInsertionSide-v1]
horizon:                    # DEVIATION: ManiSkill registers 50 / 100; the scripted experts need ~50 / 55-120 steps
  StackCube-v1: 80
  PegInsertionSide-v1: 150
sim_backend: cpu            # gpu: ManiSkill's GPU sim (many parallel envs) on a CUDA machine
baseline: baseline_heads.pt # relative to this recipe folder: StackCube's head baseline.pt, PegInsertionSide's baseline_both.pt (train_baseline.py --compose)
task_heads: true            # DEVIATION: one network per task (the paper: one shared MLP, which clones StackCube worse beside the peg's data)
actor_hidden: [256, 256]    # each head's (train_baseline.py defaults)
