"""Evaluation: the paper costs, the reproduction grid, figures and reports (coming issues)."""
