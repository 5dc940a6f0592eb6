"""Rigid-body algorithms on one configuration: forward kinematics, Jacobians, M(q), g(q), h(q, qd).
"""
