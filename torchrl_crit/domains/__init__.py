"""Domains: one module per simulator (env, perturbation space and applier, failure, labels).

Domains import their simulator inside the functions that need it and never import each other.
"""
