# The paper's gains (Azimi, Simon, Richter, DSCC 2015, PSO best) and target impedance (Eq. 8),
# plus the controller node's rate, effort limit and timeouts.
# Use: python -m controller_node --ros-args --params-file ros2_ws/config/paper_gains.yaml
controller_node:
  ros__parameters:
    Kd: [89.0, 117.0, 103.0]
    lambda: [105.0, 121.0, 98.0]
    mu: [0.013, 0.01, 0.011, 0.015, 0.015, 0.014, 0.019, 0.01]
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
