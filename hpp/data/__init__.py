"""Readers, features, rasters and datasets."""
