domain: maniskill
tasks: [StackCube-v1, PegInsertionSide-v1]  # sub-env i runs tasks[i % len]
one_hot_tasks: [StackCube-v1, PegInsertionSide-v1]
horizon:                    # DEVIATION: ManiSkill registers 50 / 100; the scripted experts need ~50 / 55-120 steps
  StackCube-v1: 80
  PegInsertionSide-v1: 150
sim_backend: cpu            # gpu: ManiSkill's GPU sim (many parallel envs) on a CUDA machine
baseline: baseline_both.pt  # relative to this recipe folder (trained on both tasks by train_baseline.py)
actor_hidden: [256, 256]      # the shipped baseline_both.pt (train_baseline.py defaults)
