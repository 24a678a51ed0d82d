"""Model-predictive control: the projected-Adam shooting planner, its objectives (Renyi
entropy, fingertip pressure) and the closed loop that runs it on the MJX hand."""
