"""Route segmentation: the U-Net, its training curriculum (stage 1, pseudo-labels, stage 2), the single-threshold
baseline, evaluation and inference."""
