"""Agents: the model-based controllers behind SB3's predict interface (learned agents come next)."""
