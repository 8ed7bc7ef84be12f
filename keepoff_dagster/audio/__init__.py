"""Audio: clips with leak-free splits, STFT, mel and gammatone features, the terrain CNN, augmentation, calibration."""
