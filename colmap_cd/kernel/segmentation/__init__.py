"""Semantic and visual segmentation backends."""
