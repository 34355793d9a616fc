"""Unsupervised training of both CAEs: one process (local) or Ray Train (ray)."""
