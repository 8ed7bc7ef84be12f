"""Trajectories: geodesy, dead reckoning, and GPS + VO fusion (EKF and RTS smoother)."""
