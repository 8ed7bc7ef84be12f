"""Route maps: every scan of a drive segmented, placed in the world with its fused pose and fused as log-odds."""
