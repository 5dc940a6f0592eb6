"""Arm-angle inverse kinematics: the elbow circle and q(tip, psi) for shoulder-elbow arms."""
