"""The RAC theory of one configuration: modal analysis (eqs. 6-17), the measure (eq. 22) and
objectives over modes.
"""
