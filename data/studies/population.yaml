# Which gains hold on a population of legs, each of the nine uncertain parameters off by
# up to ±30 % on its own (uniform, independent), at 1 kHz, with the commands applied on
# time and one period late: the paper's gains, the robust PSO gains (worst of scales
# 0.7/1.0/1.3) and the delay-tolerant PSO gains (delays 0-3). 3 334 draws x 3 gains x
# 2 delays = 20 004 rollouts; benchmarks/bench_study.py runs it, docs/studies.md has the result.
#   python -m tuner study data/studies/population.yaml --out studies/population --scheduler local:2
description: "±30 % independent per-parameter population, 1 kHz, command delay 0 and 1"
gains:
  paper: paper
  robust: ../../ros2_ws/config/pso_robust_gains.yaml
  delay_tolerant: ../../ros2_ws/config/delay_tolerant_gains.yaml
draws: 3334
seed: 2026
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
  command_delay: [0, 1]
  rate_hz: 1000
map: [I3z, command_delay]
