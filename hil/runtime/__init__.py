"""The runtime shell: the service loop on python-can, the deadline guard, the
bus, the real-time settings, and the probe an observer attaches. The only part
of the controller that touches the bus or a clock."""
