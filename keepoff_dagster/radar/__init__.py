"""Radar scans made into training data: motion compensation, label painting, shards, label quality."""
