"""The control numerics, pure and bus-free: vehicle and lateral error model,
dual-horizon prediction, the MPC and its PIQP wrapper, the estimator, the
reference and its shaping, the steer limits, the speed schedule. Built at
start-up, evaluated in the 10 ms loop."""
