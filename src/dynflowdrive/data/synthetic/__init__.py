"""The embedded synthetic driving world: its roads and traffic (``world``), the camera and LiDAR renderers,
the generator that writes a dataset (``generate``), the torch Dataset over it (``dataset``), the scene logs
as PDM scenes (``logs``) and the counterfactual futures (``counterfactual``)."""
