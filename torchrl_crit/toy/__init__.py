"""Controlled toy experiments that explain the method (the information-density experiment)."""
