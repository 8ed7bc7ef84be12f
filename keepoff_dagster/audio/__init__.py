"""Audio: clips and leak-free splits now; features and the terrain CNN arrive with their issue."""
