"""Route segmentation: the single-threshold baseline now; the U-Net and curriculum arrive with their issue."""
