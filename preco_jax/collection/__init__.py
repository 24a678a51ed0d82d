"""Passive data collection on the simulated hand: policies (scripted grasp, IndNoise,
CorNoise), batched rollouts on either backend, chunked resumable collection, grasp quality."""
