"""Simulated evaluation of a4a-served policies (``a4a-eval``).

``a4a-eval libero`` runs LIBERO suites through an a4a server (docs/libero.md). The simulator is an
optional extra (``pip install './client/python[libero]'`` with the pins of
``client/python/requirements-libero.txt``); everything here except :mod:`a4a.eval.libero_env`
imports without it.
"""
