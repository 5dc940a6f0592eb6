"""The robot model and its loaders: the immutable :class:`Robot` pytree, URDF parsing, joint limits
and arm structure.
"""
