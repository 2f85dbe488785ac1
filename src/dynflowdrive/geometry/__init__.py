"""Geometry every data source and metric shares: planar poses, polylines and boxes (``planar``), camera
rigs and projection (``cameras``). NumPy only; it imports nothing of the package."""
