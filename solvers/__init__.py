"""Muslin's numerical core: cloth models, force terms, integrators and linear solvers.

numpy and scipy only; no I/O, no YAML, never imports ``pipeline``.
"""
