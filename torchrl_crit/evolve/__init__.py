"""The self-evolving loop (``crit-evolve``): rounds, control arm, routing, IS evaluation, report."""
