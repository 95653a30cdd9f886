points_per_dim: 11          # 11^3 = 1,331 forces over [-1, 1]^3 (step 0.2), the paper's grid
force_scale:                # newtons per unit, per task (the cube weighs 64 g, the peg 273 g)
  StackCube-v1: 0.3
  PegInsertionSide-v1: 1.5
target: object              # the manipulated object (cubeA / peg), or a robot link name
proposal:                   # the paper's ManiSkill wrapper, exactly
  epsilon: 0.01
  kappa: exp
  beta: 3.0
  gate_threshold: 0.5
  guard_threshold: 0.01
