"""Trajectories: geodesy now; the EKF, smoother and labelled tracks arrive with their issue."""
