import dynflowdrive  # noqa: F401  first, so that NumPy is capped in the test processes too (numpy_dispatch.py)
