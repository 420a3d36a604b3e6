"""The supervisor: the controller's pure cycle (frames in, command out, time as
an argument) and its state machine. Runs in the 10 ms loop."""
