# Tuned by the paper's PSO (tuner pso), robust (worst of scales 0.7,1,1.3), seed 0
# 72 particles x 20 generations, 1000 Hz, 4 s, gait: CSU treadmill data (gtk_leg2d_rawdata.txt), 2 strides
# best cost 3.247215 (first generation 3.263146), 4320 rollouts
# reproduce: python -m tuner pso --population 72 --iterations 20 --seed 0 --rate 1000 --duration 4 --robust --robust-scales 0.7,1,1.3 --aggregate worst --out ros2_ws/config/pso_robust_gains.yaml
controller_node:
  ros__parameters:
    Kd: [79.4017159070069, 129.70167916277904, 50.10792271117876]
    lambda: [51.7144456065896, 84.05508319565833, 104.35584286158259]
    mu: [0.00553630511937972, 0.00888099504983667, 0.007462289731074218, 0.00291270056176385,
      0.007301389442300089, 0.002998897927915356, 0.004022609100060103, 0.004368184519355217]
    phi: [0.5, 0.5, 0.5]
    impedance_mass: [10.0, 10.0, 10.0]
    impedance_damping: [10000.0, 1000.0, 1000.0]
    impedance_stiffness: [500000.0, 20000.0, 20000.0]
    rate_hz: 1000.0
    effort_limit: [10000.0, 10000.0, 10000.0]
    state_timeout_s: 0.05
    max_state_age_s: 0.05
    reference_timeout_s: 0.05
    use_sim_time: false
