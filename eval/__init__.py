"""Batched evaluation of policies on the MJX safety tasks, OSRL-normalised scores and reports."""
