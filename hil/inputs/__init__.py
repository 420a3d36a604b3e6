"""The input checks: validity per received message and the verdict that gates
steering, with the plausibility checks across messages. Runs in the 10 ms loop."""
