# Tuned by the paper's PSO (tuner pso), nominal plant, seed 0
# 72 particles x 20 generations, 1000 Hz, 4 s, gait: CSU treadmill data (gtk_leg2d_rawdata.txt), 2 strides
# best cost 3.234281 (first generation 3.241041), 1440 rollouts
# reproduce: python -m tuner pso --population 72 --iterations 20 --seed 0 --rate 1000 --duration 4 --out ros2_ws/config/pso_nominal_gains.yaml
controller_node:
  ros__parameters:
    Kd: [134.25043704964705, 96.1102854984063, 139.6166131273949]
    lambda: [52.17408422600092, 73.61570347796338, 114.21299645633424]
    mu: [0.0028701449016390237, 0.0063859021953349224, 0.007329532594365502, 0.0056127658244183205,
      0.00354695829011802, 0.004268998919187824, 0.006255947336712731, 0.0035562581162336374]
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
