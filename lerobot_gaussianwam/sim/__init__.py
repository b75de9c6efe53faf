"""Recorded datasets: the MuJoCo tabletop and LIBERO with its simulator channels."""

DATASET_KIND = "recorded dataset"  # what the recorders' output directories are (files.atomic_directory)
