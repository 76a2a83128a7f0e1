"""Evaluation: the paper's costs and stability verdict; the grid, figures and reports come next."""
