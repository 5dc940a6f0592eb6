"""Batched evaluation over tips x arm angles: the generic vmapped kernel and the fused fast kernel,
chunked.
"""
