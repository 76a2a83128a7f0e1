"""Training scripts for the Stable-Baselines3 agents (coming issues)."""
