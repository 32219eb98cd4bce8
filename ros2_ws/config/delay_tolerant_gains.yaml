# Tuned by the paper's PSO (tuner pso), nominal plant, seed 0
# 72 particles x 20 generations, 1000 Hz, 4 s, gait: CSU treadmill data (gtk_leg2d_rawdata.txt), 2 strides, commands applied 0,1,2,3 period(s) late
# best cost 3.196066 (first generation 3.230797), 5760 rollouts
# adaptation_bound: not tuned, set for the rig (p̂ kept within ±50 % of nominal; lockstep and
# --command-delay 0..3 over 60 s give the same Table II without it: docs/hardware.md)
# reproduce: python -m tuner pso --population 72 --iterations 20 --seed 0 --rate 1000 --duration 4 --kd-bounds 10,150 --lambda-bounds 10,150 --command-delay 0,1,2,3 --out ros2_ws/config/delay_tolerant_gains.yaml
controller_node:
  ros__parameters:
    Kd: [109.03798115147217, 101.04143975575288, 10.279128665226738]
    lambda: [55.0455124097363, 128.18045098237062, 28.331240419052918]
    mu: [0.006343296567346818, 0.0070996057092166266, 0.004840909254921145, 0.00447821357414993,
      0.005004634580505526, 0.008943388733606656, 0.005921990729083133, 0.0061728596840225905]
    phi: [0.5, 0.5, 0.5]
    adaptation_bound: 0.5
    impedance_mass: [10.0, 10.0, 10.0]
    impedance_damping: [10000.0, 1000.0, 1000.0]
    impedance_stiffness: [500000.0, 20000.0, 20000.0]
    rate_hz: 1000.0
    effort_limit: [10000.0, 10000.0, 10000.0]
    state_timeout_s: 0.05
    max_state_age_s: 0.05
    reference_timeout_s: 0.05
    use_sim_time: false
