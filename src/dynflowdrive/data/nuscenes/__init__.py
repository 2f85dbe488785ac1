"""nuScenes: the devkit reader (``reader``), the prepared cache and its Dataset (``cache``), and the export
of a synthetic dataset in nuScenes v1.0 form that tests them (``export``)."""
