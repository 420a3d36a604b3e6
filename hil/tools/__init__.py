"""Tools around the controller, not in its loop: the pairing of plant and
controller (demo, tests), the paper's closed-loop experiment and figures, the
timing benchmark and the solver tuning. The controller never imports these."""
