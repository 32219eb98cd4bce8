# An example robustness study (docs/studies.md): the paper's and the robust gains on
# 100 plants whose nine uncertain parameters are each off by up to ±30 % on their own,
# each plant run with its commands applied 0, 1 and 2 control periods late, at 1 kHz.
#   python -m tuner study data/studies/example.yaml --out studies/example
description: "example: paper vs robust gains, ±30 % per parameter, command delay 0-2"
gains:
  paper: paper
  robust: ../../ros2_ws/config/pso_robust_gains.yaml
draws: 100
seed: 1
axes:
  m1: {uniform: [0.7, 1.3]}
  m2: {uniform: [0.7, 1.3]}
  m3: {uniform: [0.7, 1.3]}
  c2: {uniform: [0.7, 1.3]}
  c3: {uniform: [0.7, 1.3]}
  I2z: {uniform: [0.7, 1.3]}
  I3z: {uniform: [0.7, 1.3]}
  f: {uniform: [0.7, 1.3]}
  b: {uniform: [0.7, 1.3]}
  command_delay: [0, 1, 2]
map: [I3z, command_delay]
