"""The per-object pipeline run inside Ray tasks: load, normalise, sample, metrics, render, write."""
