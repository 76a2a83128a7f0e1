"""Agents behind SB3's ``predict`` contract.

The paper's controllers as policies (``controller_policy``), the residual env on a controller
(``residual``), trained agents loaded from ``viscobal train`` runs (``loader``; the shipped ones
in ``agents/trained/``; a run directory's file names in ``run_files``), and the SB3 adapter of
the batched vector env (``sb3_vec_env``).
"""
