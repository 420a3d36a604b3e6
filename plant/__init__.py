"""The plant emulator: the vehicle, its steering, camera and IMU, on the same
CAN bus as the controller. ``plant run`` is its command line."""
