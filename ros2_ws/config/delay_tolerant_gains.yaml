# Tuned by the paper's PSO (tuner pso), nominal plant, seed 0
# 72 particles x 20 generations, 1000 Hz, 4 s, gait: CSU treadmill data (gtk_leg2d_rawdata.txt), 2 strides, commands applied 0,1,2 period(s) late
# best cost 3.061578 (first generation 3.212963), 4320 rollouts
# reproduce: python -m tuner pso --population 72 --iterations 20 --seed 0 --rate 1000 --duration 4 --kd-bounds 10,150 --lambda-bounds 10,150 --command-delay 0,1,2 --out ros2_ws/config/delay_tolerant_gains.yaml
controller_node:
  ros__parameters:
    Kd: [71.2474509793597, 106.17805523485559, 34.048531602478896]
    lambda: [10.0, 61.02084886919993, 118.82611728894524]
    mu: [0.00719581646624459, 0.008045972360620872, 0.006094094311238976, 0.0024390319266723868,
      0.007170681509731884, 0.003493165661099405, 0.00438556970714395, 0.0038993999093442254]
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
