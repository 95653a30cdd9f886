points_per_dim: 11          # 11^3 = 1,331 forces over [-1, 1]^3 (step 0.2), the paper's grid
force_scale:                # newtons per unit, per task (the cube weighs 64 g, the peg 273 g)
  StackCube-v1: 0.15        # the StackCube clone fails 10.0% [6.2%, 15.0%] here (200 held-out seeds; 9.5% without forces, 12.5% at 0.2 N)
  PegInsertionSide-v1: 1.5
target: object              # the manipulated object (cubeA / peg), or a robot link name
proposal:                   # the paper's ManiSkill wrapper, exactly
  epsilon: 0.01
  kappa: exp
  beta: 3.0
  gate_threshold: 0.5
  guard_threshold: 0.01
