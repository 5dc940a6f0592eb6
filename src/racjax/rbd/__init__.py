"""Rigid-body algorithms on one configuration: forward kinematics, Jacobians, M(q), g(q) and
h(q, qd)."""
