"""Agents: learned policies and controller adapters behind one predict interface (coming issues)."""
