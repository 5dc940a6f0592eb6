"""Redundancy resolution (eq. 23): the arm-angle resolver and the projected-gradient resolver."""
