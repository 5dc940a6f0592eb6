"""Reproduction of the paper's section V: analysis, report and figures."""
