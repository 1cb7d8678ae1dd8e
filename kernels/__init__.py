"""Warp kernels of mocap (installed as ``mocap.kernels``): kernels and ``@wp.func`` only.

One module per stage (DESIGN section 1); host code in ``mocap/`` launches them.
"""
